"""Per-frame measurements, independent of the voxel grid (kept out of the hot modules)."""

import warp as wp

wp.set_module_options({"enable_backward": False})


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
    vertex carries a nonzero force, its distance [m] to the mesh (-1 elsewhere).

    One closest-point query serves both: the winding-number query walks the BVH to
    the exact closest point on the closest triangle (as the unsigned query does) and
    adds the generalised winding number for inside/outside.
    """
    t = wp.tid()
    i = indices[t]
    x = positions[i]
    q = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance)
    d = float(0.0)
    g = float(-1.0)
    if q.result:
        dist = wp.length(x - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign < 0.0:
            d = dist
        if wp.length_sq(forces[i]) > 0.0:
            g = dist
    depth[t] = d
    gap[t] = g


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
    x = positions[i]
    q = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance)
    d = float(0.0)
    g = float(-1.0)
    h = float(-1.0)
    if q.result:
        dist = wp.length(x - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign < 0.0:
            d = dist
        if wp.length_sq(forces[i]) > 0.0:
            g = dist
        if wp.length_sq(other[i]) > 0.0:
            h = dist
    depth[t] = d
    gap[t] = g
    other_gap[t] = h


@wp.kernel
def accumulate_sum(values: wp.array(dtype=wp.vec3), total: wp.array(dtype=wp.vec3)):
    """total[0] += sum of ``values`` (a running sum over substeps)."""
    wp.atomic_add(total, 0, values[wp.tid()])
