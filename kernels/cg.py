"""Kernels of the implicit integrator's conjugate-gradient solve and step update.

The system's products and Jacobian data are in ``voxcol.kernels.implicit``; these are
the vector operations of PCG on the free degrees of freedom (``mask`` 1 on a free
vertex, 0 on a constrained one), the right-hand side of backward Euler and the
integration of its velocity change.
"""

from enum import IntEnum

import warp as wp

wp.set_module_options({"enable_backward": False})


# -- conjugate gradients -----------------------------------------------------------------
# Scalars live on the device, so an iteration never waits for the host: one float array
# ``sc`` indexed by CGScalar (host) / the constants below (kernels); hist[k] = r.r after
# iteration k, count[0] = iterations done.
class CGScalar(IntEnum):
    """Index of each CG scalar in ``sc``."""

    RZ_OLD = 0  # r.z of the previous iteration
    RZ_NEW = 1  # r.z of this one
    PAP = 2  # p.Ap
    RR = 3  # r.r
    REFERENCE = 4  # |b_f|^2, the reference of the relative residual


RZ_OLD = wp.constant(int(CGScalar.RZ_OLD))
RZ_NEW = wp.constant(int(CGScalar.RZ_NEW))
PAP = wp.constant(int(CGScalar.PAP))
RR = wp.constant(int(CGScalar.RR))
REFERENCE = wp.constant(int(CGScalar.REFERENCE))
NUM_CG_SCALARS = 8


@wp.kernel
def rhs(
    f: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    v: wp.array(dtype=wp.vec3),
    kv: wp.array(dtype=wp.vec3),
    v0: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    beta: float,
    inertia: float,
    h: float,
    b: wp.array(dtype=wp.vec3),
):
    """b = h (f + m g - beta m v) - h^2 K v - inertia m (v - v0) (K v in ``kv``).

    The linearly implicit step: inertia 0, v = v0 the velocity at the step's start.
    A Newton iteration at x = x0 + h v (``voxcol.implicit.newton``): kv = 0, inertia 1,
    b is minus h times the incremental potential's gradient (inertia 0: a load step's
    potential energy alone)."""
    i = wp.tid()
    m = mass[i]
    b[i] = h * (f[i] + m * gravity - (beta * m) * v[i]) - (h * h) * kv[i] - (inertia * m) * (v[i] - v0[i])


@wp.kernel
def residual_start(
    b: wp.array(dtype=wp.vec3),
    ax: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=float),
    pinv: wp.array(dtype=wp.mat33),
    reference: int,
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    sc: wp.array(dtype=float),
):
    """r = S (b - A x), z = P r, p = z; r.z into sc[RZ_NEW], r.r into sc[RR] (and into
    sc[REFERENCE], the reference |b_f|^2, when ``reference``)."""
    i = wp.tid()
    ri = mask[i] * (b[i] - ax[i])
    zi = pinv[i] * ri
    r[i] = ri
    z[i] = zi
    p[i] = zi
    wp.atomic_add(sc, RZ_NEW, wp.dot(ri, zi))
    rr = wp.dot(ri, ri)
    wp.atomic_add(sc, RR, rr)
    if reference != 0:
        wp.atomic_add(sc, REFERENCE, rr)


@wp.kernel
def zero_scalars(sc: wp.array(dtype=float), count: wp.array(dtype=wp.int32)):
    for k in range(NUM_CG_SCALARS):
        sc[k] = 0.0
    count[0] = 0


@wp.kernel
def cg_roll(sc: wp.array(dtype=float)):
    """Before an iteration: r.z(new) becomes r.z(old); clear the accumulators."""
    sc[RZ_OLD] = sc[RZ_NEW]
    sc[RZ_NEW] = 0.0
    sc[PAP] = 0.0
    sc[RR] = 0.0


@wp.kernel
def filter_dot(y: wp.array(dtype=wp.vec3), p: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float),
               sc: wp.array(dtype=float)):
    """y = S y; p.y into sc[PAP]."""
    i = wp.tid()
    yi = mask[i] * y[i]
    y[i] = yi
    wp.atomic_add(sc, PAP, wp.dot(p[i], yi))


@wp.kernel
def add_filter_dot(y: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), p: wp.array(dtype=wp.vec3),
                   mask: wp.array(dtype=float), sc: wp.array(dtype=float)):
    """y = S (y + b); p.y into sc[PAP]: ``add_vectors`` then ``filter_dot`` in one pass
    (the same operations in the same order)."""
    i = wp.tid()
    yi = mask[i] * (y[i] + b[i])
    y[i] = yi
    wp.atomic_add(sc, PAP, wp.dot(p[i], yi))


@wp.func
def cg_step_vertex(
    i: int,
    p: wp.array(dtype=wp.vec3),
    ap: wp.array(dtype=wp.vec3),
    sc: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
) -> wp.vec3:
    """alpha = r.z / p.Ap; x += alpha p; r -= alpha Ap; returns r_i."""
    pap = sc[PAP]
    alpha = float(0.0)
    if pap > 0.0:
        alpha = sc[RZ_OLD] / pap
    x[i] = x[i] + alpha * p[i]
    ri = r[i] - alpha * ap[i]
    r[i] = ri
    return ri


@wp.func
def cg_update_vertex(
    i: int,
    p: wp.array(dtype=wp.vec3),
    ap: wp.array(dtype=wp.vec3),
    pinv: wp.array(dtype=wp.mat33),
    sc: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
) -> wp.vec3:
    """The step (``cg_step_vertex``), then z = P r; new r.z, r.r; returns r_i."""
    ri = cg_step_vertex(i, p, ap, sc, x, r)
    zi = pinv[i] * ri
    z[i] = zi
    wp.atomic_add(sc, RZ_NEW, wp.dot(ri, zi))
    wp.atomic_add(sc, RR, wp.dot(ri, ri))
    return ri


@wp.kernel
def cg_update(
    p: wp.array(dtype=wp.vec3),
    ap: wp.array(dtype=wp.vec3),
    pinv: wp.array(dtype=wp.mat33),
    sc: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
):
    cg_update_vertex(wp.tid(), p, ap, pinv, sc, x, r, z)


@wp.func
def cg_direction_vertex(i: int, zi: wp.vec3, sc: wp.array(dtype=float), p: wp.array(dtype=wp.vec3)):
    """p = z + (r.z new / r.z old) p."""
    beta = float(0.0)
    if sc[RZ_OLD] > 0.0:
        beta = sc[RZ_NEW] / sc[RZ_OLD]
    p[i] = zi + beta * p[i]


@wp.kernel
def cg_direction(z: wp.array(dtype=wp.vec3), sc: wp.array(dtype=float), p: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    cg_direction_vertex(i, z[i], sc, p)


@wp.kernel
def cg_record(sc: wp.array(dtype=float), hist: wp.array(dtype=float), count: wp.array(dtype=wp.int32)):
    k = count[0]
    if k < hist.shape[0]:
        hist[k] = sc[RR]
    count[0] = k + 1


# -- integration and vector helpers ----------------------------------------------------
@wp.kernel
def integrate(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    dv: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=float),
    h: float,
):
    """Free vertices: v += dv, x += h v (constrained ones are left to their drivers)."""
    i = wp.tid()
    if mask[i] == 0.0:
        return
    vi = v[i] + dv[i]
    v[i] = vi
    x[i] = x[i] + h * vi


@wp.kernel
def mask_vector(a: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float), keep_free: int):
    """Zero the constrained entries (keep_free=1) or the free ones (keep_free=0)."""
    i = wp.tid()
    free = mask[i] != 0.0
    if (keep_free != 0) != free:
        a[i] = wp.vec3(0.0)


@wp.kernel
def add_vectors(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3)):
    """a += b."""
    i = wp.tid()
    a[i] = a[i] + b[i]


@wp.kernel
def add_masked(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float)):
    """a += S b."""
    i = wp.tid()
    a[i] = a[i] + mask[i] * b[i]


@wp.kernel
def max_free_length(a: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float), out: wp.array(dtype=float)):
    """out[0] = max |a| over free vertices (out must start at zero)."""
    i = wp.tid()
    if mask[i] != 0.0:
        wp.atomic_max(out, 0, wp.length(a[i]))


@wp.kernel
def scale_vectors(a: wp.array(dtype=wp.vec3), factor: float):
    i = wp.tid()
    a[i] = factor * a[i]


@wp.kernel
def free_force_norms(
    f: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    gravity: wp.vec3,
    mask: wp.array(dtype=float),
    out: wp.array(dtype=float),
):
    """out[0] = max |f + m g| and out[1] = sum |f + m g|^2 over free vertices."""
    i = wp.tid()
    if mask[i] == 0.0:
        return
    g = f[i] + mass[i] * gravity
    wp.atomic_max(out, 0, wp.length(g))
    wp.atomic_add(out, 1, wp.dot(g, g))


# -- LinearOperator forms for warp.optim.linear.cg (the "warp" solver) ---------------------
@wp.kernel
def masked_axpby(ap: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float),
                 alpha: float, beta: float, z: wp.array(dtype=wp.vec3)):
    """z = alpha S ap + beta y (the LinearOperator form for warp.optim.linear.cg)."""
    i = wp.tid()
    z[i] = alpha * mask[i] * ap[i] + beta * y[i]


@wp.kernel
def block_axpby(m: wp.array(dtype=wp.mat33), x: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3),
                alpha: float, beta: float, z: wp.array(dtype=wp.vec3)):
    """z = alpha P x + beta y (block-Jacobi preconditioner as a LinearOperator)."""
    i = wp.tid()
    z[i] = alpha * (m[i] * x[i]) + beta * y[i]


# -- Newton iterations on the incremental potential (voxcol.implicit.newton) ---------------
@wp.kernel
def line_point(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_start: wp.array(dtype=wp.vec3),
    v_start: wp.array(dtype=wp.vec3),
    dv: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=float),
    alpha: float,
    h: float,
    move_velocity: int,
):
    """Free vertices: x = x_start + alpha h dv and (move_velocity) v = v_start + alpha dv."""
    i = wp.tid()
    if mask[i] == 0.0:
        return
    x[i] = x_start[i] + (alpha * h) * dv[i]
    if move_velocity != 0:
        v[i] = v_start[i] + alpha * dv[i]


@wp.kernel
def inertia_energies(
    x: wp.array(dtype=wp.vec3),
    x0: wp.array(dtype=wp.vec3),
    v0: wp.array(dtype=wp.vec3),
    masses: wp.array(dtype=float),
    mask: wp.array(dtype=float),
    a: wp.float64,
    b: wp.float64,
    out: wp.array(dtype=wp.float64),
):
    """Per free vertex, m (a |x - x0|^2 - b v0 . (x - x0)) [J] in float64 (0 on the
    others): the inertia part of the incremental potential, a = (1 + h beta) / (2 h^2),
    b = 1 / h. The displacement is formed in float64 from the float32 positions, as
    the sum on the host adds it."""
    i = wp.tid()
    if mask[i] == 0.0:
        out[i] = wp.float64(0.0)
        return
    xi = x[i]
    xo = x0[i]
    vo = v0[i]
    dx = wp.vec3d(wp.float64(xi[0]) - wp.float64(xo[0]), wp.float64(xi[1]) - wp.float64(xo[1]),
                  wp.float64(xi[2]) - wp.float64(xo[2]))
    v = wp.vec3d(wp.float64(vo[0]), wp.float64(vo[1]), wp.float64(vo[2]))
    out[i] = wp.float64(masses[i]) * (a * wp.dot(dx, dx) - b * wp.dot(v, dx))


@wp.kernel
def free_dot(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float),
             out: wp.array(dtype=float), slot: int):
    """out[slot] += sum over free vertices of a . b."""
    i = wp.tid()
    if mask[i] != 0.0:
        wp.atomic_add(out, slot, wp.dot(a[i], b[i]))


@wp.kernel
def precondition(pinv: wp.array(dtype=wp.mat33), b: wp.array(dtype=wp.vec3), mask: wp.array(dtype=float),
                 dv: wp.array(dtype=wp.vec3)):
    """dv = S P^-1 b, block Jacobi: a descent direction where CG's is not."""
    i = wp.tid()
    dv[i] = mask[i] * (pinv[i] * b[i])
