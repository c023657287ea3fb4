"""The voxel grid of one body pair: formula (1), the moving anchor, the counting sort.

The grid is dense: ``dims`` voxels per axis of size ``voxel`` [m], flattened with x
fastest (``c = i + nx*(j + ny*k)``), so the three voxels i-1, i, i+1 of one row are
adjacent in the flat numbering and their vertices adjacent in voxel order.

Its anchor x0 is the centre of body A's bounding box, which ``accumulate_bounds``
keeps on the device in a 2-element array (lower, upper): the index kernels read it
there, so the grid follows A without the host ever seeing x0.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class Grid:
    """Shape of a voxel grid; the anchor lives separately in a ``bounds`` array."""

    dims: wp.vec3i  # voxels per axis n
    shift: wp.vec3i  # index of the voxel whose lower corner is x0 (n/2 for a full grid)
    voxel: float  # edge v [m]
    inv_voxel: float  # 1/v [1/m]; exact when v is a power of two


@wp.func
def grid_anchor(bounds: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """x0 [m]: the centre of the box (bounds[0], bounds[1])."""
    return 0.5 * (bounds[0] + bounds[1])


@wp.func
def voxel_coord(grid: Grid, anchor: wp.vec3, x: wp.vec3) -> wp.vec3i:
    """Formula (1): i = floor((x - x0)/v) + shift per axis, or (-1,-1,-1) outside.

    The test runs in float before the conversion to int, so a point far outside (or
    a NaN, for which every comparison is false) never overflows the integer.
    """
    q = (x - anchor) * grid.inv_voxel
    fx = wp.floor(q[0]) + float(grid.shift[0])
    fy = wp.floor(q[1]) + float(grid.shift[1])
    fz = wp.floor(q[2]) + float(grid.shift[2])
    inside = fx >= 0.0 and fx < float(grid.dims[0])
    inside = inside and fy >= 0.0 and fy < float(grid.dims[1])
    inside = inside and fz >= 0.0 and fz < float(grid.dims[2])
    if inside:
        return wp.vec3i(int(fx), int(fy), int(fz))
    return wp.vec3i(-1, -1, -1)


@wp.func
def flat_index(grid: Grid, c: wp.vec3i) -> int:
    return c[0] + grid.dims[0] * (c[1] + grid.dims[1] * c[2])


@wp.kernel
def reset_bounds(bounds: wp.array(dtype=wp.vec3)):
    """Empties the box so that ``accumulate_bounds`` can grow it."""
    bounds[0] = wp.vec3(1.0e30)
    bounds[1] = wp.vec3(-1.0e30)


@wp.kernel
def accumulate_bounds(
    positions: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.int32),
    bounds: wp.array(dtype=wp.vec3),
):
    """Grows ``bounds`` (lower, upper) [m] to hold the listed vertices."""
    t = wp.tid()
    x = positions[vertices[t]]
    wp.atomic_min(bounds, 0, x)
    wp.atomic_max(bounds, 1, x)


@wp.func
def escaped(grid: Grid, anchor: wp.vec3, x: wp.vec3, half_axis: int, half_sign: int) -> bool:
    """True when ``x`` (outside the grid) is not merely behind a half grid's near face.

    A half grid covers only A's half that faces B (the ``half_sign`` side of the anchor
    along ``half_axis``), so A's other half lies behind its near face by design; any
    other way out (and a NaN, for which every comparison is false) means A outgrew it.
    """
    q = (x - anchor) * grid.inv_voxel
    out = False
    for a in range(3):
        f = wp.floor(q[a]) + float(grid.shift[a])
        behind = False
        if a == half_axis:
            if half_sign > 0:
                behind = f < 0.0
            else:
                behind = f >= float(grid.dims[a])
        if not (f >= 0.0 and f < float(grid.dims[a])) and not behind:
            out = True
    return out


@wp.kernel
def count_vertices(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    positions: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    cell_of: wp.array(dtype=wp.int32),
    rank: wp.array(dtype=wp.int32),
    outside: int,
    dropped: wp.array(dtype=wp.int32),
    half_axis: int,
    half_sign: int,
    escapes: wp.array(dtype=wp.int32),
    escapes_max: wp.array(dtype=wp.int32),
    box_max: wp.array(dtype=wp.vec3),
):
    """Step 1 of the counting sort: each vertex's voxel and its rank within it.

    The rank is what the atomic add returns, so the scatter needs no second atomic
    and, on one CPU thread, keeps the vertices of a voxel in list order. Vertices
    outside the grid are counted in ``dropped[0]``; they get cell -1 (dropped) when
    ``outside`` < 0, else they are all sorted into the extra cell ``outside``.

    For body A (``outside`` < 0) the vertices that left the grid other than behind a
    half grid's near face (``escaped``) are counted in ``escapes[0]`` (zeroed by the
    caller before each launch) and ``escapes_max[0]`` keeps the largest such count of
    any launch since it was zeroed: the last vertex to count sees the launch's total.
    ``box_max[0]`` keeps the largest extent [m] per axis of the box ``bounds`` since
    it was zeroed, so the host can size a grid that holds A again.
    """
    t = wp.tid()
    anchor = grid_anchor(bounds)
    x = positions[vertices[t]]
    if outside < 0 and t == 0:
        wp.atomic_max(box_max, 0, bounds[1] - bounds[0])
    c = voxel_coord(grid, anchor, x)
    cell = int(outside)
    if c[0] < 0:
        wp.atomic_add(dropped, 0, 1)
        if outside < 0:
            cell_of[t] = -1
            if escaped(grid, anchor, x, half_axis, half_sign):
                n = wp.atomic_add(escapes, 0, 1)
                wp.atomic_max(escapes_max, 0, n + 1)
            return
    else:
        cell = flat_index(grid, c)
    cell_of[t] = cell
    rank[t] = wp.atomic_add(counts, cell, 1)


@wp.kernel
def scatter_vertices(
    positions: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.int32),
    cell_of: wp.array(dtype=wp.int32),
    rank: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    copy_positions: int,
    sorted_index: wp.array(dtype=wp.int32),
    sorted_positions: wp.array(dtype=wp.vec3),
):
    """Step 3: vertex indices (and, if asked, positions) into voxel order."""
    t = wp.tid()
    cell = cell_of[t]
    if cell < 0:
        return
    slot = offsets[cell] + rank[t]
    i = vertices[t]
    sorted_index[slot] = i
    if copy_positions != 0:
        sorted_positions[slot] = positions[i]


@wp.kernel
def scatter_order(
    positions: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.int32),
    cell_of: wp.array(dtype=wp.int32),
    rank: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    sorted_positions: wp.array(dtype=wp.vec3),
):
    """Step 3 for the query side: list positions t (not vertex indices) and
    positions into voxel order, so that consecutive queries read the same rows."""
    t = wp.tid()
    cell = cell_of[t]
    if cell < 0:
        return
    slot = offsets[cell] + rank[t]
    order[slot] = t
    sorted_positions[slot] = positions[vertices[t]]


@wp.kernel
def voxel_coords(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    out: wp.array(dtype=wp.vec3i),
):
    """Formula (1) for arbitrary points, for inspection and tests."""
    t = wp.tid()
    out[t] = voxel_coord(grid, grid_anchor(bounds), points[t])
