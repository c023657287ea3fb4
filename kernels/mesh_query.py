"""Queries of a closed triangle surface (wp.Mesh) for building lattices from meshes.

Used once per body at construction, never in a step: kept in their own module with
no backward pass so that a run that builds no mesh body compiles none of them.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def store_closest(
    mesh: wp.uint64,
    t: int,
    x: wp.vec3,
    hit: bool,
    f: int,
    u: float,
    v: float,
    closest: wp.array(dtype=wp.vec3),
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec2),
):
    """Writes point t's closest point, face and barycentric (u, v); with no hit, the
    point itself, face -1 and (0, 0)."""
    if hit:
        closest[t] = wp.mesh_eval_position(mesh, f, u, v)
        face[t] = f
        bary[t] = wp.vec2(u, v)
    else:
        closest[t] = x
        face[t] = -1
        bary[t] = wp.vec2(0.0, 0.0)


@wp.kernel
def closest_and_winding(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_distance: float,
    closest: wp.array(dtype=wp.vec3),
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec2),
    inside: wp.array(dtype=wp.int32),
):
    """Per point: the closest point on the mesh, its face and barycentric (u, v), and
    whether the generalised winding number puts the point inside (1) or not (0).
    A point with no face within ``max_distance`` gets face -1."""
    t = wp.tid()
    x = points[t]
    q = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance)
    store_closest(mesh, t, x, q.result, q.face, q.u, q.v, closest, face, bary)
    inside[t] = wp.where(q.sign < 0.0, 1, 0)


@wp.kernel
def closest_unsigned(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_distance: float,
    closest: wp.array(dtype=wp.vec3),
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec2),
):
    """Per point: the closest point on the mesh, its face and barycentric (u, v); face -1
    when no face lies within ``max_distance`` (no sign: the surface may be open)."""
    t = wp.tid()
    x = points[t]
    q = wp.mesh_query_point_no_sign(mesh, x, max_distance)
    store_closest(mesh, t, x, q.result, q.face, q.u, q.v, closest, face, bary)


@wp.kernel
def ray_hit_distance(
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    directions: wp.array(dtype=wp.vec3),
    max_distance: float,
    distance: wp.array(dtype=float),
):
    """Per ray: the distance to the first triangle it hits, ``max_distance`` if none."""
    t = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[t], directions[t], max_distance)
    distance[t] = wp.where(q.result, q.t, max_distance)
