"""Internal pressure of a closed cavity (a fluid-filled expander) and rigid walls."""

import warp as wp

from .penalty import ContactRule, Penalty, penalty_response

wp.set_module_options({"enable_backward": False})


@wp.kernel
def accumulate_enclosed_volume(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    volume: wp.array(dtype=float),
):
    """Adds each triangle's share of the enclosed volume [m^3] (divergence theorem).

    ``triangles`` face out of the enclosed region; ``volume`` must start at zero.
    """
    t = wp.tid()
    a = positions[triangles[t, 0]]
    b = positions[triangles[t, 1]]
    c = positions[triangles[t, 2]]
    wp.atomic_add(volume, 0, wp.dot(a, wp.cross(b, c)) / 6.0)


@wp.kernel
def apply_fill_pressure(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    volume: wp.array(dtype=float),
    target_volume: float,
    bulk_modulus: float,
    forces: wp.array(dtype=wp.vec3),
    pressure: wp.array(dtype=float),
):
    """Pushes the cavity walls out with p = K * (V_target - V) / V_target [Pa], p >= 0.

    The fluid follows its fill: a pressure that rises as the cavity falls behind the
    target volume, and none when it is ahead (a slack expander does not suck). Each
    triangle's force p * area * normal [N] goes in thirds to its corners.
    """
    t = wp.tid()
    p = wp.max(bulk_modulus * (target_volume - volume[0]) / target_volume, 0.0)
    if t == 0:
        pressure[0] = p
    i = triangles[t, 0]
    j = triangles[t, 1]
    k = triangles[t, 2]
    a = positions[i]
    # cross(b - a, c - a) is twice the area along the outward normal.
    f = (p / 6.0) * wp.cross(positions[j] - a, positions[k] - a)
    wp.atomic_add(forces, i, f)
    wp.atomic_add(forces, j, f)
    wp.atomic_add(forces, k, f)


@wp.func
def wall_rule(
    i: int,
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    point: wp.vec3,
    normal: wp.vec3,
    stiffness: float,
    damping: float,
) -> ContactRule:
    """A fixed plane through ``point`` [m] with unit ``normal`` (towards the allowed
    side) on vertex ``i``: the penalty law with overlap -d, d = (x - point) . normal,
    taper 1 and no friction, so k * (-d) plus damping of approach.

    Energy k d^2 / 2 behind the plane: the elastic force is exactly -dE/dx, and
    kn n n^T exactly -df/dx. The slot has the vertex as b and no A vertex.
    """
    law = Penalty()
    law.stiffness = stiffness
    law.damping = damping
    law.friction = 0.0
    law.slip_speed = 0.0
    law.reach = 0.0
    d = wp.dot(positions[i] - point, normal)
    r = penalty_response(normal, -d, velocities[i], law, 1.0)
    if r.kn > 0.0:
        r.idx = wp.vec4i(i, -1, -1, -1)
        r.w = wp.vec3(0.0)
    return r


@wp.kernel
def apply_plane_wall(
    indices: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    point: wp.vec3,
    normal: wp.vec3,
    stiffness: float,
    damping: float,
    forces: wp.array(dtype=wp.vec3),
    wall_force: wp.array(dtype=wp.vec3),
):
    """``wall_rule`` on each vertex of ``indices``. ``wall_force`` accumulates the
    total force [N] the wall exerts (for the metrics)."""
    r = wall_rule(indices[wp.tid()], positions, velocities, point, normal, stiffness, damping)
    if r.idx[0] < 0:
        return
    wp.atomic_add(forces, r.idx[0], r.f)
    wp.atomic_add(wall_force, 0, r.f)


@wp.kernel
def wall_energy(
    indices: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    point: wp.vec3,
    normal: wp.vec3,
    stiffness: float,
    damping: float,
    energy: wp.array(dtype=float),
):
    """Each vertex's elastic energy [J] behind the wall into ``energy`` (0 in front)."""
    t = wp.tid()
    energy[t] = wall_rule(indices[t], positions, velocities, point, normal, stiffness, damping).energy
