"""Nonlinear spring laws and the spring force kernel.

Every law is written in terms of the engineering strain ``eps = (L - L0) / L0`` and
the small-strain stiffness ``k`` [N/m] of the spring:

    tension T(eps) = k * L0 * g(eps)        [N], positive when stretched
    tangent dT/dL  = k * g'(eps)            [N/m]
    energy  U(eps) = k * L0**2 * G(eps)     [J], with G' = g and G(0) = 0

with ``g(0) = 0`` and ``g'(0) = 1``, so ``k`` keeps its meaning for every law and the
rule from Young's modulus to ``k`` (see ``voxcol.materials``) holds at small strain.

Law parameters live in a per-spring ``vec2`` (``p0``, ``p1``):

* LINEAR:       g = eps
* CUBIC:        g = eps + p0 * eps**3                  (p0 = k3/k1 >= 0)
* EXPONENTIAL:  g = (exp(p0*eps) - 1)/p0 for eps >= 0, eps below  (Fung-like, p0 > 0;
                tissue stiffens in tension, the compression branch stays linear so a
                crushed spring does not lose its stiffness)
* BILINEAR:     g = eps for |eps| <= p0, beyond it the slope is p1 = k2/k1
                (two stiffness regions, as breast tissue shows under indentation)
"""

import warp as wp

from .types import SpringLaw

wp.set_module_options({"enable_backward": False})


@wp.struct
class Springs:
    """The springs of one body, passed to kernels as one argument."""

    pairs: wp.array(dtype=wp.vec2i)  # vertex indices (i, j)
    rest_length: wp.array(dtype=float)  # L0 [m]
    stiffness: wp.array(dtype=float)  # k, small-strain [N/m]
    damping: wp.array(dtype=float)  # c, along the spring [N*s/m]
    law: wp.array(dtype=wp.int32)  # a SpringLaw id
    law_params: wp.array(dtype=wp.vec2)  # (p0, p1) of the law, dimensionless


@wp.func
def law_shape(law: int, p: wp.vec2, eps: float) -> wp.vec3:
    """(g, g', G) of a law at strain ``eps``: normalised tension, slope, energy."""
    if law == SpringLaw.CUBIC:
        e2 = eps * eps
        return wp.vec3(eps + p[0] * e2 * eps, 1.0 + 3.0 * p[0] * e2, 0.5 * e2 + 0.25 * p[0] * e2 * e2)
    if law == SpringLaw.EXPONENTIAL:
        if eps >= 0.0:
            b = p[0]
            ex = wp.exp(b * eps)
            return wp.vec3((ex - 1.0) / b, ex, ((ex - 1.0) / b - eps) / b)
        return wp.vec3(eps, 1.0, 0.5 * eps * eps)
    if law == SpringLaw.BILINEAR:
        knee = p[0]
        ratio = p[1]
        a = wp.abs(eps)
        if a <= knee:
            return wp.vec3(eps, 1.0, 0.5 * eps * eps)
        s = wp.sign(eps)
        over = a - knee
        return wp.vec3(s * (knee + ratio * over), ratio, 0.5 * knee * knee + knee * over + 0.5 * ratio * over * over)
    return wp.vec3(eps, 1.0, 0.5 * eps * eps)


@wp.func
def spring_law(law: int, p: wp.vec2, k: float, rest_length: float, length: float):
    """(T [N], dT/dL [N/m], U [J]) of a spring of length ``length`` [m]; T = dU/dL."""
    eps = (length - rest_length) / rest_length
    g = law_shape(law, p, eps)
    return k * rest_length * g[0], k * g[1], k * rest_length * rest_length * g[2]


@wp.func
def spring_rule(xi: wp.vec3, xj: wp.vec3, law: int, p: wp.vec2, k: float, rest_length: float):
    """The elastic rule of one spring between ``xi`` and ``xj`` [m], for the force,
    the Jacobian and the energy alike: (n, T, kt, kg, U) with n the unit direction
    i -> j, T the tension [N], kt = dT/dL and kg = T/L [N/m] (the along and across
    stiffness of -df/dx, see ``voxcol.kernels.implicit``) and U the energy [J].

    The force on i is T n (``spring_force`` adds the damping). A spring of zero
    length has no direction: n and kg are 0 there, and so is its force.
    """
    d = xj - xi
    length = wp.length(d)
    tension, kt, energy = spring_law(law, p, k, rest_length, length)
    n = wp.vec3(0.0)
    kg = float(0.0)
    if length > 0.0:
        n = d / length
        kg = tension / length
    return n, tension, kt, kg, energy


@wp.func
def spring_force(n: wp.vec3, tension: float, c: float, vi: wp.vec3, vj: wp.vec3) -> wp.vec3:
    """Force [N] of a spring on its first vertex (the second gets the opposite):
    tension along n plus damping ``c * dL/dt``, dL/dt = (vj - vi) . n, so damping
    never resists rigid motion."""
    rate = wp.dot(vj - vi, n)
    return (tension + c * rate) * n


@wp.kernel
def accumulate_spring_forces(
    springs: Springs,
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
):
    """Adds every spring's force into ``forces`` [N] of both its vertices."""
    s = wp.tid()
    ij = springs.pairs[s]
    i = ij[0]
    j = ij[1]
    n, tension, kt, kg, energy = spring_rule(positions[i], positions[j], springs.law[s], springs.law_params[s],
                                             springs.stiffness[s], springs.rest_length[s])
    f = spring_force(n, tension, springs.damping[s], velocities[i], velocities[j])
    wp.atomic_add(forces, i, f)
    wp.atomic_sub(forces, j, f)


@wp.kernel
def evaluate_spring_law(
    law: int,
    params: wp.vec2,
    stiffness: float,
    rest_length: float,
    lengths: wp.array(dtype=float),
    tension: wp.array(dtype=float),
    tangent: wp.array(dtype=float),
    energy: wp.array(dtype=float),
):
    """Tension [N], tangent [N/m] and energy [J] of one law at many lengths [m]."""
    t = wp.tid()
    tn, kt, u = spring_law(law, params, stiffness, rest_length, lengths[t])
    tension[t] = tn
    tangent[t] = kt
    energy[t] = u


@wp.kernel
def spring_energies(
    springs: Springs,
    positions: wp.array(dtype=wp.vec3),
    energy: wp.array(dtype=float),
):
    """Elastic energy [J] of every spring at the current positions."""
    s = wp.tid()
    ij = springs.pairs[s]
    n, tension, kt, kg, u = spring_rule(positions[ij[0]], positions[ij[1]], springs.law[s], springs.law_params[s],
                                        springs.stiffness[s], springs.rest_length[s])
    energy[s] = u
