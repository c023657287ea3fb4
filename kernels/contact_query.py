"""Contact queries of body B's vertices against the voxel grid of body A.

Output goes into a ``Contacts`` struct whose arrays are sized up front: a pair past
the capacity is not written but raises ``needed[0]`` to the capacity it would have
taken, which the host reads once per frame (no synchronisation inside a step).
"""

import warp as wp

from .voxel_grid import Grid, flat_index, grid_anchor, voxel_coord

wp.set_module_options({"enable_backward": False})


@wp.struct
class Contacts:
    """Pairs (A vertex, B vertex) found in one substep, plus each B vertex's nearest."""

    pairs: wp.array(dtype=wp.vec2i)  # (index in A, index in B), body numbering
    distance: wp.array(dtype=float)  # |x_b - x_a| [m]
    count: wp.array(dtype=wp.int32)  # [1] pairs found this substep, may exceed capacity
    needed: wp.array(dtype=wp.int32)  # [1] largest count that overflowed since last check
    nearest: wp.array(dtype=wp.int32)  # [S_B] nearest partner in A of each B surface vertex, or -1
    nearest_distance: wp.array(dtype=float)  # [S_B] its distance [m], or -1


@wp.struct
class SortedA:
    """Body A's vertices in voxel order, as the counting sort left them."""

    counts: wp.array(dtype=wp.int32)  # per voxel
    offsets: wp.array(dtype=wp.int32)  # per voxel, exclusive prefix sum of counts
    index: wp.array(dtype=wp.int32)  # A vertex index at each slot
    positions: wp.array(dtype=wp.vec3)  # A position at each slot (if copied) [m]
    copied: int  # 1 when ``positions`` holds the copy, else read through ``index``


@wp.func
def slot_position(a: SortedA, positions_a: wp.array(dtype=wp.vec3), s: int) -> wp.vec3:
    if a.copied != 0:
        return a.positions[s]
    return positions_a[a.index[s]]


@wp.func
def emit_pair(contacts: Contacts, ia: int, ib: int, d: float):
    slot = wp.atomic_add(contacts.count, 0, 1)
    if slot < contacts.pairs.shape[0]:
        contacts.pairs[slot] = wp.vec2i(ia, ib)
        contacts.distance[slot] = d
    else:
        wp.atomic_max(contacts.needed, 0, slot + 1)


@wp.func
def closer(d2: float, i: int, best_d2: float, best: int) -> bool:
    """Strict order on (distance^2, index): ties go to the lower index, whatever the
    order the voxel lists hold (which is not fixed on a GPU)."""
    if best < 0:
        return True
    if d2 < best_d2:
        return True
    return d2 == best_d2 and i < best


# Hits of one B vertex wait in a thread-local buffer of this many and go out with one
# atomic reservation: a per-hit branch into the atomic counter mispredicts on about
# one candidate in six, which cost more than the distance tests themselves.
HIT_BUFFER = 32
hit_indices = wp.types.vector(length=HIT_BUFFER, dtype=wp.int32)
hit_distances_sq = wp.types.vector(length=HIT_BUFFER, dtype=wp.float32)


@wp.func
def flush_hits(
    hit_a: hit_indices,
    hit_d2: hit_distances_sq,
    n: int,
    ib: int,
    best: int,
    best_d2: float,
    pairs: wp.array(dtype=wp.vec2i),
    distance: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    needed: wp.array(dtype=wp.int32),
):
    """Writes the ``n`` buffered hits of B vertex ``ib`` as pairs, reserving their
    slots with one atomic add, and returns the nearest (A index, d^2) among them and
    (best, best_d2): the first met at the smallest distance."""
    base = wp.atomic_add(count, 0, n)
    capacity = pairs.shape[0]
    for q in range(n):
        slot = base + q
        if slot < capacity:
            pairs[slot] = wp.vec2i(hit_a[q], ib)
            distance[slot] = wp.sqrt(hit_d2[q])
        if hit_d2[q] < best_d2:
            best = hit_a[q]
            best_d2 = hit_d2[q]
    if base + n > capacity:
        wp.atomic_max(needed, 0, base + n)
    return best, best_d2


@wp.kernel
def query_radius(
    grid: Grid,
    counts_a: wp.array(dtype=wp.int32),
    offsets_a: wp.array(dtype=wp.int32),
    index_a: wp.array(dtype=wp.int32),
    sorted_positions_a: wp.array(dtype=wp.vec3),
    copied_a: int,
    positions_a: wp.array(dtype=wp.vec3),
    counts_b: wp.array(dtype=wp.int32),
    offsets_b: wp.array(dtype=wp.int32),
    order_b: wp.array(dtype=wp.int32),
    sorted_positions_b: wp.array(dtype=wp.vec3),
    vertices_b: wp.array(dtype=wp.int32),
    radius: float,
    pairs: wp.array(dtype=wp.vec2i),
    distance: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    needed: wp.array(dtype=wp.int32),
    nearest: wp.array(dtype=wp.int32),
    nearest_distance: wp.array(dtype=float),
):
    """Every A vertex strictly closer than ``radius`` [m] to each B vertex.

    One thread per voxel of B's counting sort (``counts_b``, ``offsets_b``; the
    extra last cell holds the B vertices outside the grid, which get no partner),
    so the B vertices of a voxel are visited together and read the same A rows from
    cache. Each searches its voxel and the 26 neighbours, complete because v >= r.
    The three voxels of a row are adjacent in the flat numbering, so each of the 9
    rows is one contiguous run of slots. The distance test is branch-free: every
    candidate is written to the hit buffer and the buffer length grows by the test's
    outcome. The arrays come as plain arguments, not in the structs, because Warp's
    CPU code specialises contiguous argument arrays to constant strides: a third
    faster in this loop. The nearest partner is the first met at the smallest
    distance (exact ties only matter to which vertex the "normal" rule takes).
    """
    cell = wp.tid()
    b0 = offsets_b[cell]
    b1 = b0 + counts_b[cell]
    nx = grid.dims[0]
    ny = grid.dims[1]
    nz = grid.dims[2]
    if cell == nx * ny * nz:
        for t in range(b0, b1):
            nearest[order_b[t]] = -1
            nearest_distance[order_b[t]] = -1.0
        return
    if b1 == b0:
        return
    r2 = radius * radius
    ci = cell % nx
    cj = (cell / nx) % ny
    ck = cell / (nx * ny)
    i0 = wp.max(ci - 1, 0)
    i1 = wp.min(ci + 1, nx - 1)
    j0 = wp.max(cj - 1, 0)
    j1 = wp.min(cj + 1, ny - 1)
    k0 = wp.max(ck - 1, 0)
    k1 = wp.min(ck + 1, nz - 1)
    hit_a = hit_indices()
    hit_d2 = hit_distances_sq()
    # while loops: Warp's range iterator costs more in these loops
    t = int(b0)
    while t < b1:
        x = sorted_positions_b[t]
        tb = order_b[t]
        ib = vertices_b[tb]
        best = int(-1)
        best_d2 = float(r2)
        n = int(0)
        k = int(k0)
        while k <= k1:
            j = int(j0)
            while j <= j1:
                row = nx * (j + ny * k)
                s = offsets_a[row + i0]
                end = offsets_a[row + i1] + counts_a[row + i1]
                while s < end:
                    xa = wp.vec3()
                    if copied_a != 0:
                        xa = sorted_positions_a[s]
                    else:
                        xa = positions_a[index_a[s]]
                    d2 = wp.length_sq(x - xa)
                    hit_a[n] = index_a[s]
                    hit_d2[n] = d2
                    n += wp.where(d2 < r2, 1, 0)
                    if n == HIT_BUFFER:
                        best, best_d2 = flush_hits(hit_a, hit_d2, n, ib, best, best_d2, pairs, distance, count,
                                                   needed)
                        n = 0
                    s += 1
                j += 1
            k += 1
        if n > 0:
            best, best_d2 = flush_hits(hit_a, hit_d2, n, ib, best, best_d2, pairs, distance, count, needed)
        nearest[tb] = best
        if best >= 0:
            nearest_distance[tb] = wp.sqrt(best_d2)
        else:
            nearest_distance[tb] = -1.0
        t += 1


@wp.kernel
def query_voxel(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    a: SortedA,
    positions_a: wp.array(dtype=wp.vec3),
    order_b: wp.array(dtype=wp.int32),
    sorted_positions_b: wp.array(dtype=wp.vec3),
    vertices_b: wp.array(dtype=wp.int32),
    contacts: Contacts,
):
    """The paper's rule: a B vertex whose voxel holds an A vertex collides.

    It is paired with the nearest A vertex of that voxel (ties to the lower index,
    so the answer does not depend on the order of the voxel lists), with no
    distance test and no neighbour search. B vertices in voxel order, as above.
    """
    t = wp.tid()
    tb = order_b[t]
    ib = vertices_b[tb]
    x = sorted_positions_b[t]
    best = int(-1)
    best_d2 = float(0.0)
    c = voxel_coord(grid, grid_anchor(bounds), x)
    if c[0] >= 0:
        cell = flat_index(grid, c)
        start = a.offsets[cell]
        for s in range(start, start + a.counts[cell]):
            d2 = wp.length_sq(x - slot_position(a, positions_a, s))
            ia = a.index[s]
            if closer(d2, ia, best_d2, best):
                best = ia
                best_d2 = d2
    contacts.nearest[tb] = best
    if best >= 0:
        d = wp.sqrt(best_d2)
        contacts.nearest_distance[tb] = d
        emit_pair(contacts, best, ib, d)
    else:
        contacts.nearest_distance[tb] = -1.0
