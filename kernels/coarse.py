"""The coarse level of the implicit solver's two-level preconditioner.

Vertices are grouped into aggregates (blocks of the rest lattice); the coarse space
is one rigid translation per aggregate, P the 0/1 prolongation (vertex i moves with
its aggregate a(i); constrained vertices belong to none). The coarse matrix
A_c = P^T A P is assembled here from the same Jacobian data as the fine product
(dense, 3 rows per aggregate), and each CG iteration adds P A_c^-1 P^T r to the
block-Jacobi z. Kept in their own module: only runs that ask for it compile them.
"""

import warp as wp

from .cg import RZ_NEW, cg_direction_vertex, cg_update_vertex
from .implicit import ContactJac, block, hess_block

wp.set_module_options({"enable_backward": False})


@wp.func
def add_block(ac: wp.array2d(dtype=float), a: int, b: int, m: wp.mat33):
    for r in range(3):
        for c in range(3):
            wp.atomic_add(ac, 3 * a + r, 3 * b + c, m[r, c])


@wp.kernel
def coarse_mass(mass: wp.array(dtype=float), aggregate: wp.array(dtype=wp.int32), cm: float,
                ac: wp.array2d(dtype=float)):
    i = wp.tid()
    a = aggregate[i]
    if a < 0:
        return
    for r in range(3):
        wp.atomic_add(ac, 3 * a + r, 3 * a + r, cm * mass[i])


@wp.kernel
def coarse_springs(
    pairs: wp.array(dtype=wp.vec2i),
    n: wp.array(dtype=wp.vec3),
    ks: wp.array(dtype=float),
    kg: wp.array(dtype=float),
    c: wp.array(dtype=float),
    aggregate: wp.array(dtype=wp.int32),
    ck: float,
    cc: float,
    ac: wp.array2d(dtype=float),
):
    """A spring inside one aggregate does not resist its translation: it adds nothing.
    One whose other end is constrained ties the free end's aggregate to it."""
    t = wp.tid()
    ij = pairs[t]
    a = aggregate[ij[0]]
    b = aggregate[ij[1]]
    if a == b:
        return
    m = block(n[t], ck * ks[t] + cc * c[t], ck * kg[t])
    if a >= 0:
        add_block(ac, a, a, m)
    if b >= 0:
        add_block(ac, b, b, m)
    if a >= 0 and b >= 0:
        add_block(ac, a, b, -m)
        add_block(ac, b, a, -m)


@wp.kernel
def coarse_cells(
    corners: wp.array2d(dtype=wp.int32),
    grad: wp.array2d(dtype=wp.vec3),
    kv: wp.array(dtype=float),
    aggregate: wp.array(dtype=wp.int32),
    ck: float,
    ac: wp.array2d(dtype=float),
):
    """ck (K/V0) (P^T g)(P^T g)^T of each cell whose corners span aggregates (a
    translation of the whole cell keeps its volume: the others add nothing)."""
    cell = wp.tid()
    a0 = aggregate[corners[cell, 0]]
    spans = int(0)
    for i in range(1, 8):
        if aggregate[corners[cell, i]] != a0:
            spans = 1
    if spans == 0:
        return
    k = ck * kv[cell]
    for i in range(8):
        ai = aggregate[corners[cell, i]]
        if ai >= 0:
            for j in range(8):
                aj = aggregate[corners[cell, j]]
                if aj >= 0:
                    add_block(ac, ai, aj, k * wp.outer(grad[cell, i], grad[cell, j]))


@wp.kernel
def coarse_contacts(jac: ContactJac, aggregate: wp.array(dtype=wp.int32), ck: float, cc: float,
                    ac: wp.array2d(dtype=float)):
    """A contact acts on u = p_b - sum_k w_k p_k: its block times the coefficients
    (1, -w_1, -w_2, -w_3) of the aggregates of (b, k1, k2, k3), plus ck times its
    stiffness blocks where it is ``full``."""
    t = wp.tid()
    idx = jac.idx[t]
    if idx[0] < 0:
        return
    w = jac.w[t]
    m = block(jac.n[t], ck * jac.kn[t] + cc * jac.cn[t], ck * jac.kt[t] + cc * jac.cf[t])
    coef = wp.vec4(1.0, -w[0], -w[1], -w[2])
    full = jac.full[t] != 0
    for i in range(4):
        if idx[i] >= 0:
            ai = aggregate[idx[i]]
            if ai >= 0:
                for j in range(4):
                    if idx[j] >= 0:
                        aj = aggregate[idx[j]]
                        if aj >= 0:
                            if full:
                                add_block(ac, ai, aj, (coef[i] * coef[j]) * m + ck * hess_block(jac, t, i, j))
                            else:
                                add_block(ac, ai, aj, (coef[i] * coef[j]) * m)


@wp.kernel
def restrict(r: wp.array(dtype=wp.vec3), aggregate: wp.array(dtype=wp.int32), rc: wp.array(dtype=float)):
    """rc = P^T r."""
    i = wp.tid()
    a = aggregate[i]
    if a < 0:
        return
    ri = r[i]
    for k in range(3):
        wp.atomic_add(rc, 3 * a + k, ri[k])


@wp.kernel
def coarse_solve(inverse: wp.array2d(dtype=float), rc: wp.array(dtype=float), ec: wp.array(dtype=float)):
    """ec = A_c^-1 rc, one row per thread."""
    row = wp.tid()
    s = float(0.0)
    for col in range(rc.shape[0]):
        s += inverse[row, col] * rc[col]
    ec[row] = s


@wp.kernel
def prolong_add(
    ec: wp.array(dtype=float),
    aggregate: wp.array(dtype=wp.int32),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    scale: float,
    sc: wp.array(dtype=float),
):
    """z += scale P ec, and r . (scale P ec) into sc[RZ_NEW] (the CG's r.z)."""
    i = wp.tid()
    a = aggregate[i]
    if a < 0:
        return
    e = scale * wp.vec3(ec[3 * a], ec[3 * a + 1], ec[3 * a + 2])
    z[i] = z[i] + e
    wp.atomic_add(sc, RZ_NEW, wp.dot(r[i], e))


# -- the CG iteration with the coarse level, fused -------------------------------------
@wp.kernel
def cg_update_restrict(
    p: wp.array(dtype=wp.vec3),
    ap: wp.array(dtype=wp.vec3),
    pinv: wp.array(dtype=wp.mat33),
    sc: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    aggregate: wp.array(dtype=wp.int32),
    rc: wp.array(dtype=float),
):
    """The CG update (``cg_update``), and rc = P^T r of the new residual."""
    i = wp.tid()
    ri = cg_update_vertex(i, p, ap, pinv, sc, x, r, z)
    a = aggregate[i]
    if a >= 0:
        for k in range(3):
            wp.atomic_add(rc, 3 * a + k, ri[k])


@wp.kernel
def coarse_dot(rc: wp.array(dtype=float), ec: wp.array(dtype=float), sc: wp.array(dtype=float)):
    """r . (P ec) = rc . ec into sc[RZ_NEW], before the new direction needs r.z."""
    s = float(0.0)
    for k in range(rc.shape[0]):
        s += rc[k] * ec[k]
    sc[RZ_NEW] = sc[RZ_NEW] + s


@wp.kernel
def cg_direction_prolong(
    z: wp.array(dtype=wp.vec3),
    ec: wp.array(dtype=float),
    aggregate: wp.array(dtype=wp.int32),
    sc: wp.array(dtype=float),
    p: wp.array(dtype=wp.vec3),
):
    """z += P ec, then the new direction (``cg_direction``)."""
    i = wp.tid()
    zi = z[i]
    a = aggregate[i]
    if a >= 0:
        zi = zi + wp.vec3(ec[3 * a], ec[3 * a + 1], ec[3 * a + 2])
        z[i] = zi
    cg_direction_vertex(i, zi, sc, p)
