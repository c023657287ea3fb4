"""Points against a triangle mesh within a band: exact point-triangle distance through a voxel grid.

Every triangle is listed in each voxel its box, grown by the band, overlaps; a point
then only reads its own voxel, and a triangle within the band of the point has the
point inside its grown box, so it is listed there (complete), once (no duplicates).
Output as in ``find_pairs``: a count pass, a scan, a write pass into exact slots,
each point's run sorted by triangle index.
"""

import warp as wp

from .find_pairs import sort_run
from .geometry import triangle_distance_sq
from .voxel_grid import Grid, flat_index, grid_anchor

wp.set_module_options({"enable_backward": False})


@wp.kernel
def triangle_boxes(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32, ndim=2),
    band: float,
    box_lower: wp.array(dtype=wp.vec3),
    box_upper: wp.array(dtype=wp.vec3),
    bounds: wp.array(dtype=wp.vec3),
    extent_sum: wp.array(dtype=float),
):
    """Each triangle's box grown by ``band`` [m]; their union into ``bounds`` (reset
    by the caller) and the sum of the boxes' largest sides [m] into ``extent_sum``."""
    t = wp.tid()
    a = positions[triangles[t, 0]]
    b = positions[triangles[t, 1]]
    c = positions[triangles[t, 2]]
    lo = wp.min(wp.min(a, b), c) - wp.vec3(band)
    hi = wp.max(wp.max(a, b), c) + wp.vec3(band)
    box_lower[t] = lo
    box_upper[t] = hi
    wp.atomic_min(bounds, 0, lo)
    wp.atomic_max(bounds, 1, hi)
    e = hi - lo
    wp.atomic_add(extent_sum, 0, wp.max(wp.max(e[0], e[1]), e[2]))


@wp.func
def clamped_coord(grid: Grid, anchor: wp.vec3, x: wp.vec3) -> wp.vec3i:
    """Formula (1) clamped into the grid. The grid holds every box with a voxel to
    spare, so the clamp only guards the anchor's rounding from ever indexing out."""
    q = (x - anchor) * grid.inv_voxel
    c = wp.vec3i(0)
    for a in range(3):
        f = wp.clamp(wp.floor(q[a]) + float(grid.shift[a]), 0.0, float(grid.dims[a] - 1))
        c[a] = int(f)
    return c


@wp.kernel
def list_triangles(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    box_lower: wp.array(dtype=wp.vec3),
    box_upper: wp.array(dtype=wp.vec3),
    write: int,
    counts: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
):
    """``write`` = 0: count each triangle into the voxels its grown box overlaps;
    else write its index at the voxel's ``cursor`` (the offsets, advanced)."""
    t = wp.tid()
    anchor = grid_anchor(bounds)
    c0 = clamped_coord(grid, anchor, box_lower[t])
    c1 = clamped_coord(grid, anchor, box_upper[t])
    for k in range(c0[2], c1[2] + 1):
        for j in range(c0[1], c1[1] + 1):
            for i in range(c0[0], c1[0] + 1):
                cell = flat_index(grid, wp.vec3i(i, j, k))
                if write == 0:
                    wp.atomic_add(counts, cell, 1)
                else:
                    listed[wp.atomic_add(cursor, cell, 1)] = t


@wp.kernel
def band_pass(
    counts: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    box_lower: wp.array(dtype=wp.vec3),
    box_upper: wp.array(dtype=wp.vec3),
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32, ndim=2),
    order_q: wp.array(dtype=wp.int32),
    cell_of_q: wp.array(dtype=wp.int32),
    sorted_positions_q: wp.array(dtype=wp.vec3),
    vertices_q: wp.array(dtype=wp.int32),
    band: float,
    num_voxels: int,
    write: int,
    hits: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.vec2i),
    distance: wp.array(dtype=float),
):
    """Triangles strictly closer than ``band`` [m] (exact point-triangle distance)
    to each query point, from its own voxel's list; ``write`` as in
    ``find_pairs.radius_pass``, rows (point index, triangle index). A point outside
    a triangle's grown box is farther than the band from it: six comparisons spare
    most closest-point evaluations of a voxel's list."""
    s = wp.tid()
    tq = order_q[s]
    cell = cell_of_q[tq]
    if cell >= num_voxels:
        if write == 0:
            hits[tq] = 0
        return
    x = sorted_positions_q[s]
    base = int(0)
    iq = int(0)
    if write != 0:
        base = first[tq]
        iq = vertices_q[tq]
    n = int(0)
    start = offsets[cell]
    for e in range(start, start + counts[cell]):
        t = listed[e]
        lo = box_lower[t]
        hi = box_upper[t]
        if x[0] < lo[0] or x[1] < lo[1] or x[2] < lo[2] or x[0] > hi[0] or x[1] > hi[1] or x[2] > hi[2]:
            continue
        d = wp.sqrt(triangle_distance_sq(x, positions[triangles[t, 0]], positions[triangles[t, 1]],
                                         positions[triangles[t, 2]]))
        if d < band:
            if write != 0:
                pairs[base + n] = wp.vec2i(iq, t)
                distance[base + n] = d
            n += 1
    if write == 0:
        hits[tq] = n
    else:
        sort_run(pairs, distance, base, n)
