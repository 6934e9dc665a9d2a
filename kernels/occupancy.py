"""Mark the occupancy grid of each trajectory (one thread per time step x moving link).

A voxel of the world grid is occupied when its centre lies inside a link's
solid at some time step: the centre is mapped into the link frame and the
link's signed-distance grid is sampled trilinearly (inside where <= 0).
Grids are bit-packed (one uint32 holds 32 voxels), one grid per trajectory of
the chunk; the first time a bit is set the trajectory's voxel count goes up,
so the swept volume is count * h^3 with no second pass. Each trajectory's grid
is shifted by its own sub-voxel phase so that the lattice is not aligned with
the robot's base and joint axes (aligned lattices alias: a vertical joint axis
through a voxel centre gives the same error at every step).
"""

import warp as wp


@wp.func
def sdf_at(sdf: wp.array(dtype=wp.float32), base: int, n: wp.vec3i, i: int, j: int, k: int) -> float:
    if i < 0 or j < 0 or k < 0 or i >= n[0] or j >= n[1] or k >= n[2]:
        return 1.0e3  # far outside
    return sdf[base + (i * n[1] + j) * n[2] + k]


@wp.func
def sample_trilinear(sdf: wp.array(dtype=wp.float32), base: int, n: wp.vec3i, u: wp.vec3) -> float:
    # u is in voxel units with voxel centres at integers.
    i0 = int(wp.floor(u[0]))
    j0 = int(wp.floor(u[1]))
    k0 = int(wp.floor(u[2]))
    fx = u[0] - float(i0)
    fy = u[1] - float(j0)
    fz = u[2] - float(k0)
    c00 = sdf_at(sdf, base, n, i0, j0, k0) * (1.0 - fx) + sdf_at(sdf, base, n, i0 + 1, j0, k0) * fx
    c10 = sdf_at(sdf, base, n, i0, j0 + 1, k0) * (1.0 - fx) + sdf_at(sdf, base, n, i0 + 1, j0 + 1, k0) * fx
    c01 = sdf_at(sdf, base, n, i0, j0, k0 + 1) * (1.0 - fx) + sdf_at(sdf, base, n, i0 + 1, j0, k0 + 1) * fx
    c11 = sdf_at(sdf, base, n, i0, j0 + 1, k0 + 1) * (1.0 - fx) + sdf_at(sdf, base, n, i0 + 1, j0 + 1, k0 + 1) * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@wp.func
def link_transform(Td: wp.transformd) -> wp.transform:
    """A link frame (float64, from FK) as the float32 transform the kernels work in."""
    pd = wp.transform_get_translation(Td)
    qd = wp.transform_get_rotation(Td)
    return wp.transform(wp.vec3(float(pd[0]), float(pd[1]), float(pd[2])), wp.quat(float(qd[0]), float(qd[1]), float(qd[2]), float(qd[3])))


@wp.func
def voxel_range(T: wp.transform, lo_l: wp.vec3, ext: wp.vec3, origin: wp.vec3, h: float, dims: wp.vec3i, upper: int) -> wp.vec3i:
    """First (upper = 0) or last (upper = 1) voxel index, per axis, of the world AABB of a link grid's 8
    corners (link frame: lo_l .. lo_l + ext), clipped to the occupancy grid (origin, h, dims)."""
    lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    for c in range(8):
        corner = lo_l + wp.vec3(ext[0] * float(c & 1), ext[1] * float((c >> 1) & 1), ext[2] * float((c >> 2) & 1))
        w = wp.transform_point(T, corner)
        lo = wp.min(lo, w)
        hi = wp.max(hi, w)
    if upper == 0:
        return wp.vec3i(wp.max(int(wp.floor((lo[0] - origin[0]) / h - 0.5)), 0),
                        wp.max(int(wp.floor((lo[1] - origin[1]) / h - 0.5)), 0),
                        wp.max(int(wp.floor((lo[2] - origin[2]) / h - 0.5)), 0))
    return wp.vec3i(wp.min(int(wp.ceil((hi[0] - origin[0]) / h - 0.5)), dims[0] - 1),
                    wp.min(int(wp.ceil((hi[1] - origin[1]) / h - 0.5)), dims[1] - 1),
                    wp.min(int(wp.ceil((hi[2] - origin[2]) / h - 0.5)), dims[2] - 1))


@wp.func
def column_span(a: wp.vec3, dz: wp.vec3, box_lo: wp.vec3, box_hi: wp.vec3, k0: int, k1: int) -> wp.vec2:
    """(t0, t1): the part k0 <= k <= k1 of the grid column a + k * dz (link frame) inside the box (slab test);
    empty when t0 > t1. Skips most of the AABB's empty corners."""
    t0 = float(k0)
    t1 = float(k1)
    for m in range(3):
        if wp.abs(dz[m]) < 1.0e-12:
            if a[m] < box_lo[m] or a[m] > box_hi[m]:
                t1 = -1.0
        else:
            ta = (box_lo[m] - a[m]) / dz[m]
            tb = (box_hi[m] - a[m]) / dz[m]
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    return wp.vec2(t0, t1)


@wp.struct
class LinkWindow:
    """One link at one time step, as the world grid's column walk sees it (both sweep kernels walk it)."""

    Tinv: wp.transform  # world -> link frame
    first: wp.vec3i  # first voxel (i, j, k) the link grid's world AABB covers, clipped to the grid
    last: wp.vec3i  # last voxel, likewise
    box_lo: wp.vec3  # the link grid's voxel-centre box (link frame): every sample in it has its 8 neighbours
    box_hi: wp.vec3
    dz: wp.vec3  # link-frame step along a world grid column


@wp.func
def link_window(Td: wp.transformd, n: wp.vec3i, lo_l: wp.vec3, pitch: float, origin: wp.vec3, h: float,
                dims: wp.vec3i) -> LinkWindow:
    """The window of a link (frame Td, grid n x pitch from lo_l, link frame) on the grid (origin, h, dims)."""
    T = link_transform(Td)
    ext = wp.vec3(float(n[0]), float(n[1]), float(n[2])) * pitch
    w = LinkWindow()
    w.Tinv = wp.transform_inverse(T)
    w.first = voxel_range(T, lo_l, ext, origin, h, dims, 0)
    w.last = voxel_range(T, lo_l, ext, origin, h, dims, 1)
    w.box_lo = lo_l + wp.vec3(0.5, 0.5, 0.5) * pitch
    w.box_hi = lo_l + ext - wp.vec3(0.5, 0.5, 0.5) * pitch
    w.dz = wp.transform_vector(w.Tinv, wp.vec3(0.0, 0.0, h))
    return w


@wp.func
def column_start(w: LinkWindow, origin: wp.vec3, h: float, i: int, j: int) -> wp.vec3:
    """Link-frame centre of voxel (i, j, 0): column (i, j) is column_start + k * w.dz."""
    return wp.transform_point(w.Tinv, origin + wp.vec3((float(i) + 0.5) * h, (float(j) + 0.5) * h, 0.5 * h))


@wp.func
def column_ks(w: LinkWindow, a: wp.vec3) -> wp.vec2i:
    """(first, last) k of the column a + k * w.dz (from column_start) inside the link grid's voxel-centre box;
    last < first when there is none."""
    span = column_span(a, w.dz, w.box_lo, w.box_hi, w.first[2], w.last[2])
    if span[0] > span[1]:
        return wp.vec2i(0, -1)  # also guards the int conversion: otherwise span lies in [k0, k1]
    return wp.vec2i(int(wp.ceil(span[0])), int(wp.floor(span[1])))


@wp.func
def link_distance(sdf: wp.array(dtype=wp.float32), base: int, n: wp.vec3i, lo_l: wp.vec3, pitch: float,
                  p: wp.vec3) -> float:
    """The link's signed distance (trilinear in its grid: n x pitch from lo_l) at the link-frame point p."""
    return sample_trilinear(sdf, base, n, (p - lo_l) / pitch - wp.vec3(0.5, 0.5, 0.5))


@wp.kernel
def mark_sweep(
    poses: wp.array2d(dtype=wp.transformd),  # (S, L) link frames in the world (root) frame
    step_traj: wp.array(dtype=wp.int32),  # (S,) chunk-local trajectory of each step
    sdf: wp.array(dtype=wp.float32),  # all links' signed-distance grids, flattened
    link_base: wp.array(dtype=wp.int32),  # (L,) offset of each link's grid in sdf
    link_dims: wp.array(dtype=wp.vec3i),  # (L,) grid shape of each link
    link_origin: wp.array(dtype=wp.vec3),  # (L,) min corner of each link's grid, link frame
    link_pitch: wp.array(dtype=wp.float32),  # (L,)
    grid_origin: wp.vec3,  # world min corner of the occupancy grid
    phase: wp.array(dtype=wp.vec3),  # (B,) per-trajectory sub-voxel shift of the grid (de-aliasing)
    h: float,  # voxel size
    dims: wp.vec3i,  # occupancy grid shape
    words: int,  # uint32 words per trajectory grid
    bits: wp.array(dtype=wp.uint32),  # (B * words,) bit-packed grids
    counts: wp.array(dtype=wp.int32),  # (B,) occupied voxels per trajectory
):
    s, l = wp.tid()
    b = step_traj[s]
    origin = grid_origin + phase[b]
    n = link_dims[l]
    lo_l = link_origin[l]
    pitch = link_pitch[l]
    # Outside the link grid's voxel-centre box the distance is positive anyway.
    w = link_window(poses[s, l], n, lo_l, pitch, origin, h, dims)
    base = link_base[l]
    word0 = b * words
    for i in range(w.first[0], w.last[0] + 1):
        for j in range(w.first[1], w.last[1] + 1):
            a = column_start(w, origin, h, i, j)
            ks = column_ks(w, a)
            for k in range(ks[0], ks[1] + 1):
                idx = (i * dims[1] + j) * dims[2] + k
                word = word0 + (idx >> 5)
                bit = wp.uint32(1) << wp.uint32(idx & 31)
                if (bits[word] & bit) != wp.uint32(0):
                    continue  # set by an earlier step: a load is cheaper than 8 samples
                if link_distance(sdf, base, n, lo_l, pitch, a + w.dz * float(k)) <= 0.0:
                    old = wp.atomic_or(bits, word, bit)
                    if (old & bit) == wp.uint32(0):
                        wp.atomic_add(counts, b, 1)
