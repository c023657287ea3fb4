"""Two-pass contact extraction into exact slots: points against points, points against triangles.

Both queries run twice over the same candidates: a count pass writes each query
point's number of hits, an exclusive scan (``wp.utils.array_scan``) turns the counts
into first slots, and a write pass fills every point's run of slots and sorts it by
the partner's index (insertion sort: the runs are short, a few partners each). The
output is therefore sorted by (query point, partner) by construction, whatever the
order the voxel lists hold (which is not fixed on a GPU), with no atomic counter and
no overflow.

Query points come in voxel order (``voxel_grid.scatter_order``), so that
consecutive threads read the same rows of the target grid from cache.
"""

import warp as wp

from .contact_query import closer
from .voxel_grid import Grid, flat_index, grid_anchor, voxel_coord

wp.set_module_options({"enable_backward": False})


@wp.func
def sort_run(pairs: wp.array(dtype=wp.vec2i), distance: wp.array(dtype=float), start: int, n: int):
    """Insertion sort of pairs[start:start+n] (and their distances) by the second index."""
    for i in range(start + 1, start + n):
        p = pairs[i]
        d = distance[i]
        j = i - 1
        while j >= start:
            if pairs[j][1] <= p[1]:
                break
            pairs[j + 1] = pairs[j]
            distance[j + 1] = distance[j]
            j -= 1
        pairs[j + 1] = p
        distance[j + 1] = d


@wp.kernel
def radius_pass(
    grid: Grid,
    counts_t: wp.array(dtype=wp.int32),
    offsets_t: wp.array(dtype=wp.int32),
    index_t: wp.array(dtype=wp.int32),
    positions_t: wp.array(dtype=wp.vec3),
    order_q: wp.array(dtype=wp.int32),
    cell_of_q: wp.array(dtype=wp.int32),
    sorted_positions_q: wp.array(dtype=wp.vec3),
    vertices_q: wp.array(dtype=wp.int32),
    radius: float,
    write: int,
    hits: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.vec2i),
    distance: wp.array(dtype=float),
):
    """Target points strictly closer than ``radius`` [m] to each query point.

    One thread per slot of the queries' counting sort. The targets are in voxel
    order (``positions_t`` the copy, ``index_t`` their indices), the voxel is at
    least the radius, so the 27 voxels around the query's are complete; the three
    voxels of a row are adjacent in the flat numbering, so each of the 9 rows is one
    contiguous run of slots. ``write`` = 0: ``hits[q]`` = the count of query list
    position q; else the pairs (query index, target index) and distances go to
    slots ``first[q]`` on, sorted by target index. Queries in the extra last cell
    (outside the grid, so farther than the grid's margin of one radius from every
    target) have none.
    """
    s = wp.tid()
    tq = order_q[s]
    cell = cell_of_q[tq]
    nx = grid.dims[0]
    ny = grid.dims[1]
    nz = grid.dims[2]
    if cell >= nx * ny * nz:
        if write == 0:
            hits[tq] = 0
        return
    x = sorted_positions_q[s]
    r2 = radius * radius
    ci = cell % nx
    cj = (cell / nx) % ny
    ck = cell / (nx * ny)
    i0 = wp.max(ci - 1, 0)
    i1 = wp.min(ci + 1, nx - 1)
    base = int(0)
    iq = int(0)
    if write != 0:
        base = first[tq]
        iq = vertices_q[tq]
    n = int(0)
    # while loops: Warp's range iterator costs more in these loops
    k = wp.max(ck - 1, 0)
    k1 = wp.min(ck + 1, nz - 1)
    while k <= k1:
        j = wp.max(cj - 1, 0)
        j1 = wp.min(cj + 1, ny - 1)
        while j <= j1:
            row = nx * (j + ny * k)
            t = offsets_t[row + i0]
            end = offsets_t[row + i1] + counts_t[row + i1]
            if write == 0:
                while t < end:
                    n += wp.where(wp.length_sq(x - positions_t[t]) < r2, 1, 0)
                    t += 1
            else:
                while t < end:
                    d2 = wp.length_sq(x - positions_t[t])
                    if d2 < r2:
                        pairs[base + n] = wp.vec2i(iq, index_t[t])
                        distance[base + n] = wp.sqrt(d2)
                        n += 1
                    t += 1
            j += 1
        k += 1
    if write == 0:
        hits[tq] = n
    else:
        sort_run(pairs, distance, base, n)


@wp.kernel
def voxel_nearest(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    counts_t: wp.array(dtype=wp.int32),
    offsets_t: wp.array(dtype=wp.int32),
    index_t: wp.array(dtype=wp.int32),
    positions_t: wp.array(dtype=wp.vec3),
    order_q: wp.array(dtype=wp.int32),
    sorted_positions_q: wp.array(dtype=wp.vec3),
    nearest: wp.array(dtype=wp.int32),
    nearest_distance: wp.array(dtype=float),
    hits: wp.array(dtype=wp.int32),
):
    """The paper's voxel rule: per query, the nearest target of its own voxel (ties
    to the lower index), or -1; ``hits`` 1 or 0. As ``contact_query.query_voxel``."""
    s = wp.tid()
    tq = order_q[s]
    x = sorted_positions_q[s]
    best = int(-1)
    best_d2 = float(0.0)
    c = voxel_coord(grid, grid_anchor(bounds), x)
    if c[0] >= 0:
        cell = flat_index(grid, c)
        start = offsets_t[cell]
        for t in range(start, start + counts_t[cell]):
            d2 = wp.length_sq(x - positions_t[t])
            it = index_t[t]
            if closer(d2, it, best_d2, best):
                best = it
                best_d2 = d2
    nearest[tq] = best
    if best >= 0:
        nearest_distance[tq] = wp.sqrt(best_d2)
        hits[tq] = 1
    else:
        nearest_distance[tq] = -1.0
        hits[tq] = 0


@wp.kernel
def compact_nearest(
    nearest: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    """The hits in query list order: keys = nearest target, values = query list position."""
    tq = wp.tid()
    if hits[tq] != 0:
        keys[first[tq]] = nearest[tq]
        values[first[tq]] = tq


@wp.kernel
def nearest_rows(
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
    vertices_q: wp.array(dtype=wp.int32),
    nearest_distance: wp.array(dtype=float),
    pairs: wp.array(dtype=wp.vec2i),
    distance: wp.array(dtype=float),
):
    """Rows (target index, query index) after the sort by target."""
    i = wp.tid()
    tq = values[i]
    pairs[i] = wp.vec2i(keys[i], vertices_q[tq])
    distance[i] = nearest_distance[tq]
