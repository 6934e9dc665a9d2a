"""Sub-voxel swept volume: per-voxel minimum signed distance, then a volume fraction per voxel.

``min_distance_sweep`` (one thread per time step x moving link) keeps, for each voxel of each
trajectory's grid, the minimum over time steps and links of the link's signed distance at the
voxel centre, clamped to [-h/2, h/2] (only that band changes a fraction). ``fraction_volume``
(one thread per trajectory x grid slab) then sums the smoothed-Heaviside fraction
clamp(1/2 - d/h, 0, 1) of each voxel. The ramp integrates to the step over a voxel width, so a
flat face contributes its exact volume wherever it cuts the lattice (exactly so for faces along
the grid axes): the error is O(h^2) per unit of surface where counting centres is O(h), and the
volume varies continuously with the poses (no whole layers appear at once).
"""

import warp as wp
from sv_kernels.occupancy import sample_trilinear


@wp.kernel
def min_distance_sweep(
    poses: wp.array2d(dtype=wp.transformd),  # (S, L) link frames in the world (root) frame
    step_traj: wp.array(dtype=wp.int32),  # (S,) chunk-local trajectory of each step
    sdf: wp.array(dtype=wp.float32),  # all links' signed-distance grids (m, link frame), flattened
    link_base: wp.array(dtype=wp.int32),  # (L,) offset of each link's grid in sdf
    link_dims: wp.array(dtype=wp.vec3i),  # (L,) grid shape of each link
    link_origin: wp.array(dtype=wp.vec3),  # (L,) min corner of each link's grid, link frame
    link_pitch: wp.array(dtype=wp.float32),  # (L,)
    grid_origin: wp.vec3,  # world min corner of the occupancy grid
    phase: wp.array(dtype=wp.vec3),  # (B,) per-trajectory sub-voxel shift of the grid, world frame
    h: float,  # voxel size
    dims: wp.vec3i,  # occupancy grid shape
    cells: int,  # voxels per trajectory grid (dims product)
    dist: wp.array(dtype=wp.float32),  # (B * cells,) in/out: min signed distance (m), starts at h/2
):
    s, l = wp.tid()
    b = step_traj[s]
    origin = grid_origin + phase[b]
    Td = poses[s, l]
    pd = wp.transform_get_translation(Td)
    qd = wp.transform_get_rotation(Td)
    T = wp.transform(wp.vec3(float(pd[0]), float(pd[1]), float(pd[2])), wp.quat(float(qd[0]), float(qd[1]), float(qd[2]), float(qd[3])))
    Tinv = wp.transform_inverse(T)
    n = link_dims[l]
    lo_l = link_origin[l]
    pitch = link_pitch[l]
    ext = wp.vec3(float(n[0]), float(n[1]), float(n[2])) * pitch
    half = 0.5 * h

    # World AABB of the link grid's 8 corners (as mark_sweep).
    lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    for c in range(8):
        corner = lo_l + wp.vec3(ext[0] * float(c & 1), ext[1] * float((c >> 1) & 1), ext[2] * float((c >> 2) & 1))
        w = wp.transform_point(T, corner)
        lo = wp.min(lo, w)
        hi = wp.max(hi, w)
    i0 = wp.max(int(wp.floor((lo[0] - origin[0]) / h - 0.5)), 0)
    j0 = wp.max(int(wp.floor((lo[1] - origin[1]) / h - 0.5)), 0)
    k0 = wp.max(int(wp.floor((lo[2] - origin[2]) / h - 0.5)), 0)
    i1 = wp.min(int(wp.ceil((hi[0] - origin[0]) / h - 0.5)), dims[0] - 1)
    j1 = wp.min(int(wp.ceil((hi[1] - origin[1]) / h - 0.5)), dims[1] - 1)
    k1 = wp.min(int(wp.ceil((hi[2] - origin[2]) / h - 0.5)), dims[2] - 1)

    base = link_base[l]
    cell0 = b * cells
    # Voxel-centre box of the link grid: it lies 1.5 link pitches (0.75 h) outside the geometry,
    # so every centre within h/2 of the surface is inside it and clipping loses no fraction.
    box_lo = lo_l + wp.vec3(0.5, 0.5, 0.5) * pitch
    box_hi = lo_l + ext - wp.vec3(0.5, 0.5, 0.5) * pitch
    dz = wp.transform_vector(Tinv, wp.vec3(0.0, 0.0, h))  # link-frame step along a grid column
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            a = wp.transform_point(Tinv, origin + wp.vec3((float(i) + 0.5) * h, (float(j) + 0.5) * h, 0.5 * h))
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
            if t0 > t1:
                continue
            for k in range(int(wp.ceil(t0)), int(wp.floor(t1)) + 1):
                idx = cell0 + (i * dims[1] + j) * dims[2] + k
                if dist[idx] <= -half:
                    continue  # already wholly inside: its fraction cannot grow
                p = a + dz * float(k)
                u = (p - lo_l) / pitch - wp.vec3(0.5, 0.5, 0.5)
                d = sample_trilinear(sdf, base, n, u)
                if d < half:
                    wp.atomic_min(dist, idx, wp.max(d, -half))


@wp.kernel
def fraction_volume(
    dist: wp.array(dtype=wp.float32),  # (B * cells,) min signed distance per voxel (m), from min_distance_sweep
    h: float,  # voxel size
    dims: wp.vec3i,  # occupancy grid shape
    cells: int,  # voxels per trajectory grid
    partial: wp.array2d(dtype=wp.float64),  # (B, dims[0]) out: summed fractions of each x slab (voxels)
):
    b, i = wp.tid()
    # One slab per thread, summed in float64 in a fixed order: reproducible on every device.
    total = wp.float64(0.0)
    start = b * cells + i * dims[1] * dims[2]
    for m in range(dims[1] * dims[2]):
        f = wp.clamp(0.5 - dist[start + m] / h, 0.0, 1.0)
        total += wp.float64(f)
    partial[b, i] = total
