"""Sub-voxel swept volume: per-voxel minimum signed distance, then a volume fraction per voxel.

``min_distance_sweep`` (one thread per time step x moving link) keeps, for each voxel of each
trajectory's grid, the minimum over time steps and links of the link's signed distance at the
voxel centre, clamped to [-h/2, h) (the ramp reads [-h/2, h/2]; the depth fit reads outside neighbours
up to h away). ``fraction_volume`` (one thread per trajectory x grid slab) then sums the smoothed-Heaviside
fraction clamp(1/2 - d/h, 0, 1) of each voxel, or 1 for a voxel that was swept through with its six
neighbours, or the ramp of a depth fitted from its outside neighbours where that is clearly deeper (the
minimum over time of a thin part's distance stays above minus half its thickness, so the ramp alone would
count the inside and the boundary layer of a thin part's sweep as partly empty). The ramp integrates to the step over a
voxel width, so a flat face contributes its exact volume wherever it cuts the lattice (exactly so for faces along
the grid axes): the error is O(h^2) per unit of surface where counting centres is O(h), and the
volume varies continuously with the poses (no whole layers appear at once).
"""

import warp as wp
from sv_kernels.occupancy import column_ks, column_start, link_distance, link_window

# The per-voxel minimum is kept as an int32 key that orders like the float32 distance (its bits, with the
# magnitude bits of negatives flipped; sv.sweep.distance_keys does the same on the host): an int atomic_min is
# one hardware instruction on a GPU where a float one is a compare-and-swap loop, and the key decodes to the
# exact float, so the volumes are the same to the bit.


@wp.func_native("""
union { float f; int i; } u;
u.f = d;
return u.i < 0 ? u.i ^ 0x7fffffff : u.i;
""")
def distance_key(d: float) -> int: ...


@wp.func_native("""
union { float f; int i; } u;
u.i = key < 0 ? key ^ 0x7fffffff : key;
return u.f;
""")
def key_distance(key: int) -> float: ...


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
    dist: wp.array(dtype=wp.int32),  # (B * cells,) in/out: min signed distance (m) as distance_key, starts at h
):
    s, l = wp.tid()
    b = step_traj[s]
    origin = grid_origin + phase[b]
    n = link_dims[l]
    lo_l = link_origin[l]
    pitch = link_pitch[l]
    half = 0.5 * h
    inside = distance_key(-half)
    # Clipping columns to the link grid's voxel-centre box loses nothing that is read: the grid's margin
    # (sv.sweep.link_margin) puts that box more than h outside the geometry, so every centre within h of the
    # surface is inside it.
    w = link_window(poses[s, l], n, lo_l, pitch, origin, h, dims)
    base = link_base[l]
    cell0 = b * cells
    for i in range(w.first[0], w.last[0] + 1):
        for j in range(w.first[1], w.last[1] + 1):
            a = column_start(w, origin, h, i, j)
            ks = column_ks(w, a)
            for k in range(ks[0], ks[1] + 1):
                idx = cell0 + (i * dims[1] + j) * dims[2] + k
                cur = dist[idx]
                if cur <= inside:
                    continue  # already wholly inside: its fraction cannot grow
                d = link_distance(sdf, base, n, lo_l, pitch, a + w.dz * float(k))
                key = distance_key(wp.max(d, -half))
                # The atomic only where it can lower the minimum: the stored value only falls, so one read
                # earlier is an upper bound and skipping on it changes nothing, while the steps of one
                # trajectory contend for the same voxels on a GPU. (The keys start at h's: below one is in band.)
                if key < cur:
                    wp.atomic_min(dist, idx, key)


@wp.func
def distance_at(dist: wp.array(dtype=wp.int32), start: int, i: int, j: int, k: int, dims: wp.vec3i, h: float) -> float:
    """Voxel (i, j, k)'s minimum distance; h (beyond the band) outside the grid."""
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return h
    return key_distance(dist[start + (i * dims[1] + j) * dims[2] + k])


@wp.func
def _outward(acc: wp.vec4, D: float, h: float) -> wp.vec4:
    """acc = (sum D, sum D^2, axes, beyond-band flag) over the outward distances D > 0 seen so far."""
    if D <= 0.0:
        return acc
    far = acc[3]
    if D >= 0.999 * h:
        far = 1.0
    return wp.vec4(acc[0] + D, acc[1] + D * D, acc[2] + 1.0, far)


@wp.func
def plane_depth(dx: float, dy: float, dz: float, h: float) -> float:
    """Signed distance at a voxel centre of the plane seen by its outward neighbours along x, y and z (the
    larger of each axis' two neighbours' distances), or h where none can be fitted. Outside the swept solid
    the minimum over time is its exact distance; for a plane with unit normal n the outward neighbour along
    axis a reads phi + h |n_a|, so sum_a ((D_a - phi) / h)^2 = 1 (axes whose neighbours are both inside
    count as n_a = 0). Used only for voxels inside, where the stored minimum may be too shallow."""
    acc = _outward(_outward(_outward(wp.vec4(0.0), dx, h), dy, h), dz, h)
    if acc[3] > 0.0 or acc[2] == 0.0:
        return h  # a neighbour beyond the band (its distance is unknown), or none outside
    disc = acc[0] * acc[0] - acc[2] * (acc[1] - h * h)
    if disc < 0.0:
        return h
    return (acc[0] - wp.sqrt(disc)) / acc[2]


# The fitted depth replaces the stored minimum only where it is deeper by more than this (in h): a thin part's
# minimum is pinned at minus half its thickness, while near concave creases and narrow gaps the plane model
# itself is too deep by less (measured in reports/performance.md, 2026-12-21).
FIT_GAP = wp.constant(0.2)


@wp.kernel
def fraction_volume(
    dist: wp.array(dtype=wp.int32),  # (B * cells,) min signed distance per voxel (distance_key), from min_distance_sweep
    h: float,  # voxel size
    dims: wp.vec3i,  # occupancy grid shape
    cells: int,  # voxels per trajectory grid
    partial: wp.array2d(dtype=wp.float64),  # (B, dims[0]) out: summed fractions of each x slab (voxels)
):
    b, i = wp.tid()
    # One slab per thread, summed in float64 in a fixed order: reproducible on every device.
    total = wp.float64(0.0)
    start = b * cells
    for j in range(dims[1]):
        for k in range(dims[2]):
            d = key_distance(dist[start + (i * dims[1] + j) * dims[2] + k])
            f = wp.clamp(0.5 - d / h, 0.0, 1.0)
            # The minimum over time of a part's distance never goes below minus half its thickness, so the
            # ramp alone counts the inside of a thin part's sweep as 1/2 + t / 2h. A voxel whose centre and
            # six neighbours' centres were all inside some link at some step lies inside the swept solid: 1.
            # (For a thick part's face the outward neighbour is >= h / sqrt(3) farther out, so this only
            # touches voxels whose ramp is already 1.) At the sweep's boundary, the depth the outside
            # neighbours see (plane_depth) where it is clearly deeper than the stored minimum.
            if f < 1.0 and d <= 0.0:
                xm = distance_at(dist, start, i - 1, j, k, dims, h)
                xp = distance_at(dist, start, i + 1, j, k, dims, h)
                ym = distance_at(dist, start, i, j - 1, k, dims, h)
                yp = distance_at(dist, start, i, j + 1, k, dims, h)
                zm = distance_at(dist, start, i, j, k - 1, dims, h)
                zp = distance_at(dist, start, i, j, k + 1, dims, h)
                if xm <= 0.0 and xp <= 0.0 and ym <= 0.0 and yp <= 0.0 and zm <= 0.0 and zp <= 0.0:
                    f = 1.0
                else:
                    phi = plane_depth(wp.max(xm, xp), wp.max(ym, yp), wp.max(zm, zp), h)
                    if phi < d - FIT_GAP * h:
                        f = wp.clamp(0.5 - phi / h, 0.0, 1.0)
            total += wp.float64(f)
    partial[b, i] = total
