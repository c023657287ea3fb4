"""Per-frame measurements, independent of the voxel grid (kept out of the hot modules)."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def depth_and_distance(mesh: wp.uint64, x: wp.vec3, max_distance: float):
    """x's depth [m] inside the closed mesh (0 outside) and its distance [m] to the
    mesh (-1 where none lies within ``max_distance``).

    One closest-point query serves both: the winding-number query walks the BVH to
    the exact closest point on the closest triangle (as the unsigned query does) and
    adds the generalised winding number for inside/outside.
    """
    q = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance)
    d = float(0.0)
    dist = float(-1.0)
    if q.result:
        dist = wp.length(x - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign < 0.0:
            d = dist
    return d, dist


@wp.func
def selected(distance: float, marker: wp.vec3) -> float:
    """``distance`` where ``marker`` is nonzero, -1 elsewhere (or where none was found)."""
    if distance >= 0.0 and wp.length_sq(marker) > 0.0:
        return distance
    return -1.0


@wp.kernel
def surface_probe(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    max_distance: float,
    depth: wp.array(dtype=float),
    gap: wp.array(dtype=float),
):
    """Per listed vertex: depth [m] inside the closed mesh (0 outside) and, where the
    vertex carries a nonzero force, its distance [m] to the mesh (-1 elsewhere)."""
    t = wp.tid()
    i = indices[t]
    d, dist = depth_and_distance(mesh, positions[i], max_distance)
    depth[t] = d
    gap[t] = selected(dist, forces[i])


@wp.kernel
def surface_probe_two(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    other: wp.array(dtype=wp.vec3),
    max_distance: float,
    depth: wp.array(dtype=float),
    gap: wp.array(dtype=float),
    other_gap: wp.array(dtype=float),
):
    """``surface_probe`` with a second selection: ``other_gap`` is the distance where
    ``other`` is nonzero (-1 elsewhere), from the same closest-point query, so two
    selections of one state cost one query (the same values as two launches)."""
    t = wp.tid()
    i = indices[t]
    d, dist = depth_and_distance(mesh, positions[i], max_distance)
    depth[t] = d
    gap[t] = selected(dist, forces[i])
    other_gap[t] = selected(dist, other[i])


@wp.kernel
def accumulate_sum(values: wp.array(dtype=wp.vec3), total: wp.array(dtype=wp.vec3)):
    """total[0] += sum of ``values`` (a running sum over substeps)."""
    wp.atomic_add(total, 0, values[wp.tid()])
