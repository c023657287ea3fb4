"""The exact Hessian of the surface contact energy, projected to PSD per contact.

A contact of query vertex x with triangle (x_0, x_1, x_2) has the energy E(g),
g = delta - d (``surface``: E, f = E' and E'' = k min(g/delta, 1) of its docstring),
d the signed distance to the feature that holds the closest point (``Hits``:
region, n, d, w). Over the 12 coordinates (x, x_0, x_1, x_2)

    Hess E = E''(g) grad d grad d^T - f(g) Hess d,

grad d = (n, -w_0 n, -w_1 n, -w_2 n) (what the force f grad d uses). ``surface``'s
fixed-normal Jacobian is the first term; the second is the curvature of the distance:

* a corner k:  d = s |u|, u = x - x_k:  Hess_u d = (I - n n^T) / d;
* an edge (x_i, x_j):  u = x - x_i, e = x_j - x_i, t = u . e / e . e, r = u - t e = d n,
  v = u - 2 t e, from d^2 = |u|^2 - (u . e)^2 / e . e:
      Hess_uu d = (I - e e^T / e.e - n n^T) / d
      Hess_ue d = (-t I - e v^T / e.e + t n n^T) / d
      Hess_ee d = (t^2 I - v v^T / e.e - t^2 n n^T) / d;
* the face:  u = x - x_0, e_1 = x_1 - x_0, e_2 = x_2 - x_0, m = e_1 x e_2, mu = |m|,
  n = m / mu, d = u . n; with S(a) the cross-product matrix (S(a) b = a x b),
  P = (I - n n^T) / mu, u_t = u - d n, p = u_t / mu and
  Q = -(u_t n^T + n u_t^T + d (I - n n^T)) / mu^2 (= dp/dm):
      grad d = (n, e_2 x p, p x e_1)     over (u, e_1, e_2)
      Hess_uu d = 0,  Hess_u1 d = -P S(e_2),  Hess_u2 d = P S(e_1)
      Hess_11 d = -S(e_2) Q S(e_2),  Hess_22 d = -S(e_1) Q S(e_1)
      Hess_12 d = S(e_2) Q S(e_1) - S(p).

Each is written in the feature's relative coordinates y = (u, e_1, e_2) = L x (9 of
them; an edge uses (u, e), a corner u), where d is translation-free. L has full row
rank, so L^T H_y L is PSD exactly when H_y is: the projection is done on the 9x9 H_y
(cyclic Jacobi, its negative eigenvalues set to 0, H_y returned as it is when none
is negative) and mapped back, which keeps it PSD, translation-free, and equal to the
Hessian wherever that is PSD already.

Near a corner or an edge the distance's curvature 1/|d| has no bound; ``MIN_DISTANCE``
of the thickness bounds it (a vertex that close to a feature gets the curvature of
one that far; d = 0 itself has no Hessian), so CG never meets an infinite stiffness.

Damping and friction keep the fixed-normal blocks of ``surface.surface_jacobians``.
"""

from typing import Any

import warp as wp

from .geometry import REGION_EDGE, REGION_FACE, REGION_VERTEX
from .implicit import ContactJac, upper_slot, write_rule
from .surface import (Hits, SurfaceLaw, TriangleSide, contact_force, crease_weights, face_rule, gap_force,
                      has_vertex, hit_gap, ramp, signed_hit)

wp.set_module_options({"enable_backward": False})

mat99 = wp.types.matrix(shape=(9, 9), dtype=float)
vec9 = wp.types.vector(length=9, dtype=float)
mat1212 = wp.types.matrix(shape=(12, 12), dtype=float)
mat53 = wp.types.matrix(shape=(5, 3), dtype=float)  # a gradient over (x, i, j, o_a, o_b): a crease's 5 vertices

MIN_DISTANCE = wp.constant(1.0e-3)  # of the thickness: the least |d| whose 1/|d| curvature is used
JACOBI_SWEEPS = wp.constant(16)  # cyclic sweeps at most (a 9x9 converges in 5-8)


@wp.func
def feature_corners(region: int) -> wp.vec3i:
    """The triangle corners (i0, i1, i2) of y = (x - x_i0, x_i1 - x_i0, x_i2 - x_i0):
    the face (0, 1, 2); the edge opposite k (k+1, k+2, k), e_2 unused; corner k
    (k, k+1, k+2), e_1 and e_2 unused."""
    if region == REGION_FACE:
        return wp.vec3i(0, 1, 2)
    if region >= REGION_VERTEX:
        k = region - REGION_VERTEX
        return wp.vec3i(k, (k + 1) % 3, (k + 2) % 3)
    k = region - REGION_EDGE
    return wp.vec3i((k + 1) % 3, (k + 2) % 3, k)


@wp.func
def corner(pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, k: int) -> wp.vec3:
    if k == 0:
        return pa
    if k == 1:
        return pb
    return pc


@wp.func
def get_block(m: mat99, s: int, t: int) -> wp.mat33:
    b = wp.mat33(0.0)
    for r in range(3):
        for c in range(3):
            b[r, c] = m[3 * s + r, 3 * t + c]
    return b


@wp.func
def set_pair(m: mat99, s: int, t: int, b: wp.mat33) -> mat99:
    """Block (s, t) = b and (t, s) = b^T."""
    for r in range(3):
        for c in range(3):
            m[3 * s + r, 3 * t + c] = b[r, c]
            m[3 * t + c, 3 * s + r] = b[r, c]
    return m


@wp.func
def distance_hessian(region: int, x: wp.vec3, pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, n: wp.vec3, d: float,
                     d_min: float):
    """(grad d, Hess d) over y = (u, e_1, e_2) of the module docstring, for the
    feature ``region`` of triangle (pa, pb, pc), n and d the hit's; near an edge or
    a corner |d| is taken at least ``d_min`` [m] in the curvature."""
    order = feature_corners(region)
    x0 = corner(pa, pb, pc, order[0])
    u = x - x0
    grad = vec9(0.0)
    hess = mat99(0.0)
    eye = wp.identity(n=3, dtype=float)
    nn = wp.outer(n, n)
    if region == REGION_FACE:
        e1 = corner(pa, pb, pc, order[1]) - x0
        e2 = corner(pa, pb, pc, order[2]) - x0
        m = wp.cross(e1, e2)
        mu = wp.length(m)
        if mu == 0.0:
            return grad, hess
        nf = m / mu
        nn = wp.outer(nf, nf)
        dl = wp.dot(u, nf)
        ut = u - dl * nf
        p = ut / mu
        proj = (eye - nn) / mu
        q = -(wp.outer(ut, nf) + wp.outer(nf, ut) + dl * (eye - nn)) / (mu * mu)
        s1 = wp.skew(e1)
        s2 = wp.skew(e2)
        g1 = wp.cross(e2, p)
        g2 = wp.cross(p, e1)
        for i in range(3):
            grad[i] = nf[i]
            grad[3 + i] = g1[i]
            grad[6 + i] = g2[i]
        hess = set_pair(hess, 0, 1, -proj * s2)
        hess = set_pair(hess, 0, 2, proj * s1)
        hess = set_pair(hess, 1, 1, -(s2 * q * s2))
        hess = set_pair(hess, 2, 2, -(s1 * q * s1))
        hess = set_pair(hess, 1, 2, s2 * q * s1 - wp.skew(p))
        return grad, hess
    dc = d
    if wp.abs(dc) < d_min:
        dc = wp.where(dc < 0.0, -d_min, d_min)
    if region >= REGION_VERTEX:
        for i in range(3):
            grad[i] = n[i]
        hess = set_pair(hess, 0, 0, (eye - nn) / dc)
        return grad, hess
    e = corner(pa, pb, pc, order[1]) - x0
    ee = wp.dot(e, e)
    if ee == 0.0:
        return grad, hess
    t = wp.dot(u, e) / ee
    v = u - 2.0 * t * e
    for i in range(3):
        grad[i] = n[i]
        grad[3 + i] = -t * n[i]
    hess = set_pair(hess, 0, 0, (eye - wp.outer(e, e) / ee - nn) / dc)
    hess = set_pair(hess, 0, 1, (-t * eye - wp.outer(e, v) / ee + t * nn) / dc)
    hess = set_pair(hess, 1, 1, (t * t * eye - wp.outer(v, v) / ee - t * t * nn) / dc)
    return grad, hess


@wp.func
def energy_hessian(region: int, x: wp.vec3, pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, n: wp.vec3, d: float,
                   law: SurfaceLaw) -> mat99:
    """Hess E over y: E''(g) grad d grad d^T - f(g) Hess d (g = delta - d), unprojected."""
    g = law.thickness - d
    grad, hd = distance_hessian(region, x, pa, pb, pc, n, d, MIN_DISTANCE * law.thickness)
    return (law.stiffness * ramp(g, law)) * wp.outer(grad, grad) - gap_force(g, law) * hd


@wp.func
def project_psd(a: mat99) -> mat99:
    """The symmetric a with its negative eigenvalues set to 0 (cyclic Jacobi; a itself
    when none is negative)."""
    h = a
    v = wp.identity(n=9, dtype=float)
    scale = float(0.0)
    for i in range(9):
        for j in range(9):
            scale += a[i, j] * a[i, j]
    if scale == 0.0:
        return a
    for sweep in range(JACOBI_SWEEPS):
        off = float(0.0)
        for i in range(9):
            for j in range(i + 1, 9):
                off += h[i, j] * h[i, j]
        if off <= 1.0e-13 * scale:
            break
        for ip in range(8):
            for iq in range(ip + 1, 9):
                apq = h[ip, iq]
                if apq != 0.0:
                    theta = (h[iq, iq] - h[ip, ip]) / (2.0 * apq)
                    tr = float(0.0)
                    if wp.abs(theta) > 1.0e15:
                        tr = 0.5 / theta
                    else:
                        tr = wp.sign(theta) / (wp.abs(theta) + wp.sqrt(theta * theta + 1.0))
                        if theta == 0.0:
                            tr = 1.0
                    c = 1.0 / wp.sqrt(tr * tr + 1.0)
                    s = tr * c
                    for k in range(9):  # h <- h J (columns p, q)
                        hkp = h[k, ip]
                        hkq = h[k, iq]
                        h[k, ip] = c * hkp - s * hkq
                        h[k, iq] = s * hkp + c * hkq
                    for k in range(9):  # h <- J^T h (rows p, q)
                        hpk = h[ip, k]
                        hqk = h[iq, k]
                        h[ip, k] = c * hpk - s * hqk
                        h[iq, k] = s * hpk + c * hqk
                    for k in range(9):  # v <- v J
                        vkp = v[k, ip]
                        vkq = v[k, iq]
                        v[k, ip] = c * vkp - s * vkq
                        v[k, iq] = s * vkp + c * vkq
    negative = int(0)
    for i in range(9):
        if h[i, i] < 0.0:
            negative = 1
    if negative == 0:
        return a
    out = mat99(0.0)
    for k in range(9):
        lam = h[k, k]
        if lam > 0.0:
            for i in range(9):
                for j in range(9):
                    out[i, j] = out[i, j] + lam * v[i, k] * v[j, k]
    return out


@wp.func
def coefficients(order: wp.vec3i, slot: int) -> wp.vec3:
    """Coefficients of slot vertex ``slot`` (0 the query, 1 + k corner k) in
    y = (u, e_1, e_2) = L x: the query (1, 0, 0), corner i0 (-1, -1, -1), i1 (0, 1, 0),
    i2 (0, 0, 1)."""
    if slot == 0:
        return wp.vec3(1.0, 0.0, 0.0)
    k = slot - 1
    if k == order[0]:
        return wp.vec3(-1.0, -1.0, -1.0)
    if k == order[1]:
        return wp.vec3(0.0, 1.0, 0.0)
    return wp.vec3(0.0, 0.0, 1.0)


@wp.func
def slot_block(hy: mat99, order: wp.vec3i, a: int, b: int) -> wp.mat33:
    """Block (a, b) of L^T hy L over the slot's vertices (query, corner 0, 1, 2)."""
    ca = coefficients(order, a)
    cb = coefficients(order, b)
    out = wp.mat33(0.0)
    for s in range(3):
        if ca[s] != 0.0:
            for t in range(3):
                if cb[t] != 0.0:
                    out = out + (ca[s] * cb[t]) * get_block(hy, s, t)
    return out


@wp.func
def contact_hessian(region: int, x: wp.vec3, pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, n: wp.vec3, d: float,
                    law: SurfaceLaw, psd: int) -> mat99:
    """Hess E over y, projected to PSD where ``psd``."""
    hy = energy_hessian(region, x, pa, pb, pc, n, d, law)
    if psd != 0:
        hy = project_psd(hy)
    return hy


@wp.func
def add_face_gradient(m: mat53, scale: float, n: wp.vec3, tri: wp.vec3i, w: wp.vec3, i: int, j: int,
                      opposite: int) -> mat53:
    """m + scale grad d of a face contact (n on x, -w_k n on corner k) over the crease's
    vertices (x, i, j, o_a, o_b); the corner that is neither i nor j is row ``opposite``."""
    out = m
    for c in range(3):
        out[0, c] = out[0, c] + scale * n[c]
    for k in range(3):
        row = opposite
        if tri[k] == i:
            row = 1
        if tri[k] == j:
            row = 2
        for c in range(3):
            out[row, c] = out[row, c] - scale * w[k] * n[c]
    return out


@wp.func
def matrix_dot(a: Any, b: Any) -> float:
    """The sum of a[r, c] b[r, c] over every entry, row by row (one loop for the
    gradient matrices of any shape: mat53, mat93)."""
    total = float(0.0)
    for r in range(len(a)):
        for c in range(len(a[r])):
            total = total + a[r, c] * b[r, c]
    return total


@wp.func
def weight_at(tri: wp.vec3i, w: wp.vec3, v: int) -> float:
    """The weight of vertex v among triangle ``tri``'s corners (0 if not one)."""
    out = float(0.0)
    for k in range(3):
        if tri[k] == v:
            out = w[k]
    return out


@wp.func
def crease_valley(hits: Hits, side: TriangleSide, law: SurfaceLaw, t: int):
    """The positive part of the blend's cross term grad beta g^T + g grad beta^T,
    g = grad E_b - grad E_a (what keeps a vertex in the crease; at the bisector it is
    (f / B) u u^T, u = grad d_a - grad d_b): (lambda, e) with lambda = p . q + |p| |q|
    along e = (p/|p| + q/|q|) / |...| over (x, i, j, o_a, o_b), o_a's and o_b's rows
    lumped onto i and j by their weights so that it fits the partner's slot."""
    d_a = hits.d[t]
    d_b = hits.alt_d[t]
    beta, k_s, k_a, k_b = crease_weights(d_a, d_b, hits.alt_ba[t], hits.alt_bb[t], law)
    ta = side.triangles[hits.triangle[t]]
    tb = side.triangles[hits.alt[t]]
    edge = hits.alt_edge[t]
    i = edge[0]
    j = edge[1]
    n_a = hits.n[t]
    n_b = hits.alt_n[t]
    w_a = hits.w[t]
    w_b = hits.alt_w[t]
    p = mat53(0.0)  # grad beta = k_s grad s + k_a grad d_a + k_b grad d_b
    m = hits.alt_m[t]
    te = hits.alt_t[t]
    for col in range(3):
        p[0, col] = k_s * m[col]
        p[1, col] = -k_s * (1.0 - te) * m[col]
        p[2, col] = -k_s * te * m[col]
    p = add_face_gradient(p, k_b, n_b, tb, w_b, i, j, 4)
    p = add_face_gradient(p, k_a, n_a, ta, w_a, i, j, 3)
    q = mat53(0.0)  # g = f_a grad d_a - f_b grad d_b
    q = add_face_gradient(q, gap_force(law.thickness - d_a, law), n_a, ta, w_a, i, j, 3)
    q = add_face_gradient(q, -gap_force(law.thickness - d_b, law), n_b, tb, w_b, i, j, 4)
    pp = wp.sqrt(matrix_dot(p, p))
    qq = wp.sqrt(matrix_dot(q, q))
    e = mat53(0.0)
    lam = float(0.0)
    if pp > 0.0 and qq > 0.0:
        lam = matrix_dot(p, q) + pp * qq
        e = p / pp + q / qq
        norm = wp.sqrt(matrix_dot(e, e))
        if norm > 0.0:
            e = e / norm
        else:
            lam = 0.0
    # lump the opposite corners onto the edge (their weights' split keeps e translation-free)
    ra = weight_at(ta, w_a, i) / wp.max(weight_at(ta, w_a, i) + weight_at(ta, w_a, j), 1.0e-12)
    rb = weight_at(tb, w_b, i) / wp.max(weight_at(tb, w_b, i) + weight_at(tb, w_b, j), 1.0e-12)
    for col in range(3):
        e[1, col] = e[1, col] + ra * e[3, col] + rb * e[4, col]
        e[2, col] = e[2, col] + (1.0 - ra) * e[3, col] + (1.0 - rb) * e[4, col]
    return lam, wp.vec3(e[0, 0], e[0, 1], e[0, 2]), wp.vec3(e[1, 0], e[1, 1], e[1, 2]), wp.vec3(e[2, 0], e[2, 1], e[2, 2])


vec9i = wp.types.vector(length=9, dtype=wp.int32)
mat93 = wp.types.matrix(shape=(9, 3), dtype=float)  # a gradient over (x, saddle edge, a's corners, b's corners)


@wp.func
def crease_valley_general(hits: Hits, side: TriangleSide, law: SurfaceLaw, t: int):
    """``crease_valley`` for a pair that is not two faces across their shared edge (an edge
    over a ridge, or a saddle on another edge or at a vertex): the same positive part
    lambda e e^T, with grad beta and g over every vertex involved (x, the saddle edge's
    ends, both minima's triangles; a vertex met twice is one row). Returns (lambda, e_x):
    the caller spreads -e_x over its slot's corners by that contact's weights (the rows
    of e off x sum to -e_x), which keeps the x block exact and the term translation-free."""
    d_a = hits.d[t]
    d_b = hits.alt_d[t]
    beta, k_s, k_a, k_b = crease_weights(d_a, d_b, hits.alt_ba[t], hits.alt_bb[t], law)
    ta = side.triangles[hits.triangle[t]]
    tb = side.triangles[hits.alt[t]]
    edge = hits.alt_edge[t]
    n_a = hits.n[t]
    n_b = hits.alt_n[t]
    w_a = hits.w[t]
    w_b = hits.alt_w[t]
    m = hits.alt_m[t]
    te = hits.alt_t[t]
    f_a = gap_force(law.thickness - d_a, law)
    f_b = gap_force(law.thickness - d_b, law)
    ids = vec9i(-1)
    ids[1] = edge[0]
    ids[2] = edge[1]
    p = mat93(0.0)  # grad beta = k_s grad s + k_a grad d_a + k_b grad d_b
    q = mat93(0.0)  # g = f_a grad d_a - f_b grad d_b
    for c in range(3):
        p[0, c] = k_s * m[c] + k_a * n_a[c] + k_b * n_b[c]
        p[1, c] = -k_s * (1.0 - te) * m[c]
        p[2, c] = -k_s * te * m[c]
        q[0, c] = f_a * n_a[c] - f_b * n_b[c]
    for k in range(3):
        ids[3 + k] = ta[k]
        ids[6 + k] = tb[k]
        for c in range(3):
            p[3 + k, c] = -k_a * w_a[k] * n_a[c]
            p[6 + k, c] = -k_b * w_b[k] * n_b[c]
            q[3 + k, c] = -f_a * w_a[k] * n_a[c]
            q[6 + k, c] = f_b * w_b[k] * n_b[c]
    for k in range(2, 9):  # a vertex listed twice: its rows summed into the first
        first = int(-1)
        for l in range(1, k):
            if first < 0 and ids[l] == ids[k]:
                first = l
        if first >= 0:
            for c in range(3):
                p[first, c] = p[first, c] + p[k, c]
                q[first, c] = q[first, c] + q[k, c]
                p[k, c] = 0.0
                q[k, c] = 0.0
            ids[k] = -2 - k
    pp = wp.sqrt(matrix_dot(p, p))
    qq = wp.sqrt(matrix_dot(q, q))
    lam = float(0.0)
    e_x = wp.vec3(0.0)
    if pp > 0.0 and qq > 0.0:
        e = p / pp + q / qq
        norm = wp.sqrt(matrix_dot(e, e))
        if norm > 0.0:
            lam = matrix_dot(p, q) + pp * qq
            e_x = wp.vec3(e[0, 0], e[0, 1], e[0, 2]) / norm
    return lam, e_x


@wp.func
def add_valley_lumped(jac: ContactJac, slot: int, w: wp.vec3, lam: float, e_x: wp.vec3, ck: float,
                      pdiag: wp.array(dtype=wp.mat33)):
    """Adds lam e e^T to a slot (x, corners 0..2), e = (e_x, -w_0 e_x, -w_1 e_x, -w_2 e_x)."""
    coef = wp.vec4(1.0, -w[0], -w[1], -w[2])
    idx = jac.idx[slot]
    xx = lam * wp.outer(e_x, e_x)
    for a in range(4):
        for b in range(a, 4):
            blk = (coef[a] * coef[b]) * xx
            jac.hess[slot, upper_slot(a, b)] = jac.hess[slot, upper_slot(a, b)] + blk
            if a == b:
                wp.atomic_add(pdiag, idx[a], ck * blk)


@wp.func
def across_shared_edge(hits: Hits, side: TriangleSide, t: int) -> bool:
    """Two faces whose saddle is their shared edge (``crease_valley``'s case)."""
    if hits.region[t] != REGION_FACE or hits.alt_region[t] != REGION_FACE:
        return False
    ta = side.triangles[hits.triangle[t]]
    tb = side.triangles[hits.alt[t]]
    e = hits.alt_edge[t]
    return has_vertex(ta, e[0]) and has_vertex(ta, e[1]) and has_vertex(tb, e[0]) and has_vertex(tb, e[1])


@wp.func
def add_valley(jac: ContactJac, slot: int, tb: wp.vec3i, i: int, j: int, lam: float, e_x: wp.vec3, e_i: wp.vec3,
               e_j: wp.vec3, ck: float, pdiag: wp.array(dtype=wp.mat33)):
    """Adds lam e e^T over (x, i, j) to a slot whose vertices are x, tb[0..2] (tb holds i
    and j: either face of the crease)."""
    pos = wp.vec3i(0, 0, 0)  # slot positions of x, i, j
    for k in range(3):
        if tb[k] == i:
            pos[1] = k + 1
        if tb[k] == j:
            pos[2] = k + 1
    idx = jac.idx[slot]
    rows = wp.mat33(e_x[0], e_x[1], e_x[2], e_i[0], e_i[1], e_i[2], e_j[0], e_j[1], e_j[2])
    for a in range(3):
        for b in range(3):
            if pos[a] <= pos[b]:
                blk = lam * wp.outer(rows[a], rows[b])
                jac.hess[slot, upper_slot(pos[a], pos[b])] = jac.hess[slot, upper_slot(pos[a], pos[b])] + blk
                if a == b:
                    wp.atomic_add(pdiag, idx[pos[a]], ck * blk)


@wp.func
def face_hessian_slot(jac: ContactJac, slot: int, iq: int, tri: wp.vec3i, w: wp.vec3, n: wp.vec3, d: float,
                      region: int, share: float, positions_q: wp.array(dtype=wp.vec3),
                      positions_t: wp.array(dtype=wp.vec3), velocities_q: wp.array(dtype=wp.vec3),
                      velocities_t: wp.array(dtype=wp.vec3), law: SurfaceLaw, offset_q: int, offset_t: int, psd: int,
                      ck: float, cc: float, pdiag: wp.array(dtype=wp.mat33)):
    """Slot ``slot``: ``share`` times the exact Hessian block matrix of query vertex iq's
    contact with triangle ``tri`` (weights w, normal n, signed distance d [m], the
    closest point's region), with its damping and friction; nothing where g <= 0."""
    g = law.thickness - d
    if g <= 0.0:
        return
    r = face_rule(iq, tri, w, n, velocities_q, velocities_t, law, g)
    r.kn = 0.0  # the stiffness is the block matrix below
    r.cn = share * r.cn
    r.cf = share * r.cf
    write_rule(jac, slot, r, offset_q, offset_t, 0.0, ck, cc, pdiag)
    hy = contact_hessian(region, positions_q[iq], positions_t[tri[0]], positions_t[tri[1]], positions_t[tri[2]], r.n,
                         d, law, psd)
    if share != 1.0:
        hy = share * hy
    order = feature_corners(region)
    idx = jac.idx[slot]
    for a in range(4):
        for b in range(a, 4):
            jac.hess[slot, upper_slot(a, b)] = slot_block(hy, order, a, b)
        wp.atomic_add(pdiag, idx[a], ck * jac.hess[slot, upper_slot(a, a)])
    jac.full[slot] = 1


@wp.kernel
def surface_hessians(
    hits: Hits,
    side: TriangleSide,
    vertices_q: wp.array(dtype=wp.int32),
    positions_q: wp.array(dtype=wp.vec3),
    positions_t: wp.array(dtype=wp.vec3),
    velocities_q: wp.array(dtype=wp.vec3),
    velocities_t: wp.array(dtype=wp.vec3),
    law: SurfaceLaw,
    offset_q: int,
    offset_t: int,
    base: int,
    psd: int,
    base_alt: int,
    ck: float,
    cc: float,
    jac: ContactJac,
    pdiag: wp.array(dtype=wp.mat33),
):
    """The Jacobian of ``surface.surface_forces`` with the exact stiffness: slot
    ``base + t`` holds the contact's Hess E (PSD-projected where ``psd``) as its block
    matrix, and its damping and friction as ``surface_jacobians`` does (kn = 0 there);
    adds ck Hess E's diagonal blocks and the damping's to ``pdiag``. A query with a
    crease partner: slot ``base + t`` its closest face's, weighted 1 - beta, and
    ``base_alt + t`` the partner's, weighted beta (each projected), plus the positive
    part of beta's cross term (``crease_valley``; (E_a - E_b) grad^2 beta is left out, 0
    on the bisector); ``base_alt + t`` is inactive otherwise."""
    t = wp.tid()
    slot = base + t
    jac.idx[slot] = wp.vec4i(-1, -1, -1, -1)
    jac.idx[base_alt + t] = wp.vec4i(-1, -1, -1, -1)
    if hits.triangle[t] >= 0 and hits.alt[t] >= 0:
        beta, k_s, k_a, k_b = crease_weights(hits.d[t], hits.alt_d[t], hits.alt_ba[t], hits.alt_bb[t], law)
        face_hessian_slot(jac, slot, vertices_q[t], side.triangles[hits.triangle[t]], hits.w[t], hits.n[t],
                          hits.d[t], hits.region[t], 1.0 - beta, positions_q, positions_t, velocities_q, velocities_t,
                          law, offset_q, offset_t, psd, ck, cc, pdiag)
        face_hessian_slot(jac, base_alt + t, vertices_q[t], side.triangles[hits.alt[t]], hits.alt_w[t],
                          hits.alt_n[t], hits.alt_d[t], hits.alt_region[t], beta, positions_q, positions_t,
                          velocities_q, velocities_t, law, offset_q, offset_t, psd, ck, cc, pdiag)
        # the valley goes to the partner's slot, or to the closest face's where the partner's
        # gap is closed (both hold x and the shared edge's ends)
        valley_slot = base_alt + t
        valley_tri = side.triangles[hits.alt[t]]
        valley_w = hits.alt_w[t]
        if jac.idx[valley_slot][0] < 0:
            valley_slot = slot
            valley_tri = side.triangles[hits.triangle[t]]
            valley_w = hits.w[t]
        if jac.idx[valley_slot][0] >= 0:
            if across_shared_edge(hits, side, t):
                lam, e_x, e_i, e_j = crease_valley(hits, side, law, t)
                if lam > 0.0:
                    edge = hits.alt_edge[t]
                    add_valley(jac, valley_slot, valley_tri, edge[0], edge[1], lam, e_x, e_i, e_j, ck, pdiag)
            else:
                lam, e_x = crease_valley_general(hits, side, law, t)
                if lam > 0.0:
                    add_valley_lumped(jac, valley_slot, valley_w, lam, e_x, ck, pdiag)
        return
    if hit_gap(hits, law, t) <= 0.0:
        return
    face_hessian_slot(jac, slot, vertices_q[t], side.triangles[hits.triangle[t]], hits.w[t], hits.n[t], hits.d[t],
                      hits.region[t], 1.0, positions_q, positions_t, velocities_q, velocities_t, law, offset_q,
                      offset_t, psd, ck, cc, pdiag)


# -- probes for the tests ------------------------------------------------------------
@wp.kernel
def probe_contacts(
    side: TriangleSide,
    positions_t: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    triangle: wp.array(dtype=wp.int32),
    law: SurfaceLaw,
    forces: wp.array2d(dtype=wp.vec3),
    hessian: wp.array(dtype=mat1212),
    projected: wp.array(dtype=mat1212),
    region_out: wp.array(dtype=wp.int32),
):
    """Point t against triangle ``triangle[t]`` at rest (no damping, no friction) as
    ``surface_query`` and ``surface_hessians`` see it: the forces on (point, corner
    0, 1, 2) [N], Hess E over those 12 coordinates [N/m], unprojected and projected,
    and the region."""
    t = wp.tid()
    tid = triangle[t]
    tri = side.triangles[tid]
    x = points[t]
    pa = positions_t[tri[0]]
    pb = positions_t[tri[1]]
    pc = positions_t[tri[2]]
    w, region, n, d, ok = signed_hit(x, pa, pb, pc, side, positions_t, tid)
    region_out[t] = region
    if not ok:
        return
    g = law.thickness - d
    f = contact_force(g, n, wp.vec3(0.0), law)
    forces[t, 0] = f
    for k in range(3):
        forces[t, k + 1] = -w[k] * f
    order = feature_corners(region)
    for which in range(2):
        hy = contact_hessian(region, x, pa, pb, pc, n, d, law, which)
        out = mat1212(0.0)
        for a in range(4):
            for b in range(4):
                blk = slot_block(hy, order, a, b)
                for i in range(3):
                    for j in range(3):
                        out[3 * a + i, 3 * b + j] = blk[i, j]
        if which == 0:
            hessian[t] = out
        else:
            projected[t] = out


@wp.kernel
def probe_projection(a: wp.array(dtype=mat99), out: wp.array(dtype=mat99)):
    """``project_psd`` of each matrix."""
    t = wp.tid()
    out[t] = project_psd(a[t])


@wp.kernel
def probe_valley(hits: Hits, side: TriangleSide, law: SurfaceLaw, lam: wp.array(dtype=float),
                 e_x: wp.array(dtype=wp.vec3)):
    """``crease_valley_general`` of each query with a partner (lambda [N/m]
    and the query's row of e), for the tests."""
    t = wp.tid()
    if hits.triangle[t] >= 0 and hits.alt[t] >= 0:
        lt, et = crease_valley_general(hits, side, law, t)
        lam[t] = lt
        e_x[t] = et
