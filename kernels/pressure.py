"""Internal pressure of a closed cavity (a fluid-filled expander) and rigid walls."""

import warp as wp

from .penalty import ContactRule, Penalty, penalty_response

wp.set_module_options({"enable_backward": False})


@wp.func
def triangle_volume(a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """(v, w) of an outward triangle (a, b, c) [m] of a closed surface: its share
    v = a . (b x c) / 6 [m^3] of the enclosed volume V (divergence theorem) and
    w = (b - a) x (c - a) [m^2], twice its area along its outward normal.

    dV/dx of a vertex is the sum of w / 6 over its triangles: the exact gradient of
    the sum of the v (each a x b / 6 term cancels around a closed vertex fan), and,
    unlike that form, independent of where the origin lies.
    """
    return wp.dot(a, wp.cross(b, c)) / 6.0, wp.cross(b - a, c - a)


@wp.func
def fill_rule(volume: float, target_volume: float, bulk_modulus: float):
    """The fill fluid at cavity volume ``volume`` [m^3], for the force, the Jacobian
    and the energy alike: (p, kp, U) with the pressure p = K (V_t - V) / V_t [Pa],
    never negative (a slack expander does not suck), its stiffness kp = -dp/dV =
    K / V_t [Pa/m^3] while it pushes (0 otherwise) and the fluid's energy
    U = K (V_t - V)^2 / (2 V_t) [J] below the target (0 above), so that the force on
    the walls, p dV/dx, is -dU/dx.
    """
    p = wp.max(bulk_modulus * (target_volume - volume) / target_volume, 0.0)
    kp = float(0.0)
    energy = float(0.0)
    if volume < target_volume:
        kp = bulk_modulus / target_volume
        short = target_volume - volume
        energy = 0.5 * bulk_modulus * short * short / target_volume
    return p, kp, energy


@wp.kernel
def accumulate_enclosed_volume(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    reference: wp.vec3,
    volume: wp.array(dtype=float),
):
    """Adds each triangle's share of the enclosed volume [m^3] (divergence theorem),
    summed about ``reference`` [m], a point near the surface: each share is a triple
    product of the corners' offsets from it, so its float32 rounding scales with the
    body's size, not with its distance from the origin.

    ``triangles`` face out of the enclosed region; ``volume`` must start at zero.
    """
    t = wp.tid()
    v, w = triangle_volume(positions[triangles[t, 0]] - reference, positions[triangles[t, 1]] - reference,
                           positions[triangles[t, 2]] - reference)
    wp.atomic_add(volume, 0, v)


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
    """Pushes the cavity walls out with p = K * (V_target - V) / V_target [Pa], p >= 0
    (``fill_rule``): each triangle's p * area * normal [N] goes in thirds to its
    corners, which is p dV/dx summed over the surface."""
    t = wp.tid()
    p, kp, energy = fill_rule(volume[0], target_volume, bulk_modulus)
    if t == 0:
        pressure[0] = p
    i = triangles[t, 0]
    j = triangles[t, 1]
    k = triangles[t, 2]
    v, w = triangle_volume(positions[i], positions[j], positions[k])
    f = (p / 6.0) * w
    wp.atomic_add(forces, i, f)
    wp.atomic_add(forces, j, f)
    wp.atomic_add(forces, k, f)


@wp.struct
class Wall:
    """A plane wall and the vertices it holds, passed to its kernels as one argument."""

    indices: wp.array(dtype=wp.int32)  # the body's vertices it acts on
    positions: wp.array(dtype=wp.vec3)  # [m]
    velocities: wp.array(dtype=wp.vec3)  # [m/s]
    point: wp.vec3  # a point of the plane [m]
    normal: wp.vec3  # unit, towards the allowed side
    stiffness: float  # [N/m] per vertex
    damping: float  # [N*s/m] per vertex, on approach


@wp.func
def wall_rule(wall: Wall, t: int) -> ContactRule:
    """The wall on its vertex ``wall.indices[t]``: the penalty law with overlap -d, d = (x - point) . normal,
    taper 1 and no friction, so k * (-d) plus damping of approach.

    Energy k d^2 / 2 behind the plane: the elastic force is exactly -dE/dx, and
    kn n n^T exactly -df/dx. The slot has the vertex as b and no A vertex.
    """
    i = wall.indices[t]
    law = Penalty()
    law.stiffness = wall.stiffness
    law.damping = wall.damping
    law.friction = 0.0
    law.slip_speed = 0.0
    law.reach = 0.0
    d = wp.dot(wall.positions[i] - wall.point, wall.normal)
    r = penalty_response(wall.normal, -d, wall.velocities[i], law, 1.0)
    if r.kn > 0.0:
        r.idx = wp.vec4i(i, -1, -1, -1)
        r.w = wp.vec3(0.0)
    return r


@wp.kernel
def fill_energy(volume: wp.array(dtype=float), target_volume: float, bulk_modulus: float,
                energy: wp.array(dtype=float)):
    """energy[0] = the fill fluid's energy [J] at the cavity volume ``volume[0]`` [m^3]
    (``accumulate_enclosed_volume``)."""
    p, kp, u = fill_rule(volume[0], target_volume, bulk_modulus)
    energy[0] = u


@wp.kernel
def apply_plane_wall(
    wall: Wall,
    forces: wp.array(dtype=wp.vec3),
    wall_force: wp.array(dtype=wp.vec3),
):
    """``wall_rule`` on each of the wall's vertices. ``wall_force`` accumulates the
    total force [N] the wall exerts (for the metrics)."""
    r = wall_rule(wall, wp.tid())
    if r.idx[0] < 0:
        return
    wp.atomic_add(forces, r.idx[0], r.f)
    wp.atomic_add(wall_force, 0, r.f)


@wp.kernel
def wall_energy(
    wall: Wall,
    energy: wp.array(dtype=float),
):
    """Each vertex's elastic energy [J] behind the wall into ``energy`` (0 in front)."""
    t = wp.tid()
    energy[t] = wall_rule(wall, t).energy
