"""Kernels of the linearly implicit (backward Euler) integrator.

The system matrix is never assembled. Every term of the force Jacobian is kept as a
few numbers per spring or per contact, from which the products are formed:

* a spring (i, j) with unit direction n (i -> j): stiffness
  ``K = ks n n^T + kg (I - n n^T)`` with ks = dT/dL and kg = T/L (clamped at 0 in
  compression when ``psd`` is set, so K stays positive semi-definite), damping
  ``C = c n n^T``; the product adds ``-B u`` to i and ``+B u`` to j, u = p_j - p_i.
* a contact slot: a B vertex b and up to three A vertices a_k with weights w_k
  (their weights sum to one), a unit normal n, normal stiffness kn, transverse
  stiffness kt (the line rule's k (r - d)/d, negative, 0 when ``psd``), normal
  damping cn (active on approach only) and a transverse friction damping cf. With
  u = p_b - sum w_k p_a_k it adds ``B u`` to b and ``-w_k B u`` to a_k; a wall is a
  slot with no A vertex. A slot with ``full`` set (the surface rule's exact
  Hessian, ``surface_hessian``) also carries its stiffness as a symmetric 4x4 of 3x3
  blocks over (b, a0, a1, a2), the 10 upper blocks in ``hess`` (``hess_block``),
  multiplied by ck; its kn and kt are then 0 and B holds the damping alone.
* a cell volume term (``voxcol.kernels.cells``, U = K V0 (V/V0 - 1)^2 / 2): with
  g = dV/dx over its 8 corners at the start of the step, the Hessian is
  ``(K/V0) g g^T + K (V/V0 - 1) d2V/dx2``. The first part is rank one and PSD and
  is always kept; the second is indefinite (V is multilinear in the corners) and is
  dropped when ``psd`` is set (kp = 0) -- it vanishes at V = V0 anyway and is of
  relative size |V/V0 - 1|. Its 3x3 diagonal blocks are zero (each tetrahedron's
  volume is linear in each corner), so only (K/V0) g_i g_i^T enters the block
  diagonal.

A product ``y = cm * M p + ck * K p + cc * C p`` (K, C here the positive matrices
-df/dx, -df/dv) takes the three coefficients at launch, so the same data give the
system matrix (1, h^2, h), the stiffness alone (0, 1, 0) for the right-hand side,
and the Jacobian-vector products the tests compare with finite differences.

Fixed and driven vertices are filtered (Baraff & Witkin's S): ``mask`` is 1 for a
free vertex and 0 for the others; the solver keeps the prescribed velocity change of
a constrained vertex in x and works on the free ones only.
"""

import warp as wp

from .cells import cell_positions, cell_rule, cell_volume_hessian_product
from .contact_query import Contacts, SortedA
from .penalty import ContactRule, PairArrays, pair_rule
from .pressure import Wall, fill_rule, triangle_volume, wall_rule
from .springs import spring_force, spring_rule
from .voxel_grid import Grid

wp.set_module_options({"enable_backward": False})


@wp.struct
class SpringJac:
    """Per spring: n, ks = dT/dL [N/m], kg = T/L [N/m], c [N*s/m]."""

    n: wp.array(dtype=wp.vec3)
    ks: wp.array(dtype=float)
    kg: wp.array(dtype=float)
    c: wp.array(dtype=float)


@wp.struct
class ContactJac:
    """Per contact slot: vertices (b, a0, a1, a2; -1 unused, b = -1 inactive), A weights,
    normal, kn, kt [N/m], cn, cf [N*s/m]; ``full`` 1 where the slot's stiffness is the
    block matrix in ``hess`` [N/m] (10 upper blocks of a symmetric 4x4, ``hess_block``)
    instead of kn, kt. ``full`` is zeroed at every assembly (``Operator.assemble``)."""

    idx: wp.array(dtype=wp.vec4i)
    w: wp.array(dtype=wp.vec3)
    n: wp.array(dtype=wp.vec3)
    kn: wp.array(dtype=float)
    kt: wp.array(dtype=float)
    cn: wp.array(dtype=float)
    cf: wp.array(dtype=float)
    full: wp.array(dtype=wp.int32)
    hess: wp.array2d(dtype=wp.mat33)


@wp.func
def upper_slot(a: int, b: int) -> int:
    """Position of block (a, b), a <= b < 4, among the 10 upper blocks, row by row."""
    return 4 * a - (a * (a - 1)) // 2 + (b - a)


@wp.func
def hess_block(jac: ContactJac, t: int, a: int, b: int) -> wp.mat33:
    """Block (a, b) of slot t's symmetric stiffness matrix (``full`` slots)."""
    if a <= b:
        return jac.hess[t, upper_slot(a, b)]
    return wp.transpose(jac.hess[t, upper_slot(b, a)])


@wp.func
def block(n: wp.vec3, along: float, across: float) -> wp.mat33:
    """along * n n^T + across * (I - n n^T)."""
    nn = wp.outer(n, n)
    return (along - across) * nn + across * wp.identity(n=3, dtype=float)


@wp.func
def apply_block(n: wp.vec3, along: float, across: float, u: wp.vec3) -> wp.vec3:
    un = wp.dot(n, u) * n
    return along * un + across * (u - un)


# -- constraints ------------------------------------------------------------------
@wp.kernel
def set_mask(inv_masses: wp.array(dtype=float), mask: wp.array(dtype=float)):
    i = wp.tid()
    if inv_masses[i] > 0.0:
        mask[i] = 1.0
    else:
        mask[i] = 0.0


@wp.kernel
def prescribe_driven(
    indices: wp.array(dtype=wp.int32),
    offset: int,
    velocity: wp.vec3,
    velocities: wp.array(dtype=wp.vec3),
    dv: wp.array(dtype=wp.vec3),
):
    """dv of a driven vertex: the path's velocity over the step minus its velocity now."""
    t = wp.tid()
    i = indices[t] + offset
    dv[i] = velocity - velocities[i]


# -- Jacobian data ---------------------------------------------------------------
@wp.kernel
def spring_jacobians(
    pairs: wp.array(dtype=wp.vec2i),
    rest_length: wp.array(dtype=float),
    stiffness: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    law: wp.array(dtype=wp.int32),
    law_params: wp.array(dtype=wp.vec2),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    psd: int,
    ck: float,
    cc: float,
    n_out: wp.array(dtype=wp.vec3),
    ks_out: wp.array(dtype=float),
    kg_out: wp.array(dtype=float),
    pdiag: wp.array(dtype=wp.mat33),
    forces: wp.array(dtype=wp.vec3),
):
    """Each spring's force (tension plus damping, exactly as ``accumulate_spring_forces``,
    added into ``forces``) and its Jacobian: n, ks = dT/dL, kg = T/L at x (clamped
    at 0 when ``psd``); adds its block ck K + cc C to both ends of the block
    diagonal ``pdiag`` (the Jacobi preconditioner). One pass over the springs does
    both; plain array arguments, as in ``spring_product``."""
    t = wp.tid()
    ij = pairs[t]
    i = ij[0]
    j = ij[1]
    n, tension, ks, kg, energy = spring_rule(x[i], x[j], law[t], law_params[t], stiffness[t], rest_length[t])
    if psd != 0:
        ks = wp.max(ks, 0.0)
        kg = wp.max(kg, 0.0)
    n_out[t] = n
    ks_out[t] = ks
    kg_out[t] = kg
    f = spring_force(n, tension, damping[t], v[i], v[j])
    wp.atomic_add(forces, i, f)
    wp.atomic_sub(forces, j, f)
    b = block(n, ck * ks + cc * damping[t], ck * kg)
    wp.atomic_add(pdiag, i, b)
    wp.atomic_add(pdiag, j, b)


@wp.func
def add_slot_diag(pdiag: wp.array(dtype=wp.mat33), idx: wp.vec4i, w: wp.vec3, b: wp.mat33):
    if idx[0] < 0:
        return
    wp.atomic_add(pdiag, idx[0], b)
    for k in range(3):
        a = idx[k + 1]
        if a >= 0:
            wp.atomic_add(pdiag, a, (w[k] * w[k]) * b)


@wp.func
def write_rule(
    jac: ContactJac, slot: int, r: ContactRule, offset_b: int, offset_a: int, kt: float, ck: float, cc: float,
    pdiag: wp.array(dtype=wp.mat33),
):
    """Slot ``slot`` from a rule's contact (inactive where it has none), its vertices
    moved into the global numbering, ``kt`` as the caller keeps it; adds its block
    ck K + cc C into the block diagonal ``pdiag``."""
    idx = r.idx
    if idx[0] < 0:
        jac.idx[slot] = idx
        return
    for k in range(3):
        if idx[k + 1] >= 0:
            idx[k + 1] = idx[k + 1] + offset_a
    idx[0] = idx[0] + offset_b
    jac.idx[slot] = idx
    jac.w[slot] = r.w
    jac.n[slot] = r.n
    jac.kn[slot] = r.kn
    jac.kt[slot] = kt
    jac.cn[slot] = r.cn
    jac.cf[slot] = r.cf
    add_slot_diag(pdiag, idx, r.w, block(r.n, ck * r.kn + cc * r.cn, ck * kt + cc * r.cf))


@wp.kernel
def pair_contact_jacobians(
    kind: int,
    q: PairArrays,
    offset_a: int,
    offset_b: int,
    base: int,
    psd: int,
    ck: float,
    cc: float,
    jac: ContactJac,
    pdiag: wp.array(dtype=wp.mat33),
):
    """``penalty.pair_rule``'s Jacobian, one slot per thread (as ``pair_forces``):
    line: k n n^T and its negative transverse stiffness k (r - d)/d, which ``psd``
    drops; normal: k * taper n n^T; plane3: k * taper J^T n n^T J over the three A
    vertices, gap g = n . (x_B - sum w_k x_k) -- the normal, weights and taper held
    fixed over the step."""
    t = wp.tid()
    r = pair_rule(kind, q, t)
    kt = r.kt
    if psd != 0:
        kt = 0.0
    write_rule(jac, base + t, r, offset_b, offset_a, kt, ck, cc, pdiag)


@wp.kernel
def wall_jacobians(
    wall: Wall,
    offset: int,
    base: int,
    ck: float,
    cc: float,
    jac: ContactJac,
    pdiag: wp.array(dtype=wp.mat33),
):
    """``pressure.wall_rule``'s Jacobian: k n n^T behind the plane, c n n^T while
    approaching; a slot with the vertex as b and no A vertex."""
    t = wp.tid()
    r = wall_rule(wall, t)
    write_rule(jac, base + t, r, offset, 0, 0.0, ck, cc, pdiag)


@wp.kernel
def cell_jacobians(
    corners: wp.array2d(dtype=wp.int32),
    rest_volume: wp.array(dtype=float),
    modulus: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    psd: int,
    ck: float,
    grad: wp.array2d(dtype=wp.vec3),
    kv: wp.array(dtype=float),
    kp: wp.array(dtype=float),
    pdiag: wp.array(dtype=wp.mat33),
):
    """A cell volume term's Jacobian data at x (global numbering in ``corners``), from
    ``cells.cell_rule`` as the force: g_i = dV/dx_i over the 8 corners, kv = K/V0
    [Pa/m^3] and kp = K (V/V0 - 1) [Pa]
    (the indefinite term's factor, 0 when ``psd``); adds ck (K/V0) g_i g_i^T to the
    block diagonal. The force itself is computed by the force term, not here."""
    c = wp.tid()
    v0 = rest_volume[c]
    km = modulus[c]
    g6, pressure, energy = cell_rule(cell_positions(corners, c, x), v0, km)
    kv[c] = km / v0
    if psd != 0:
        kp[c] = 0.0
    else:
        kp[c] = pressure
    s = ck * km / v0
    for j in range(8):
        g = g6[j] / 6.0
        grad[c, j] = g
        wp.atomic_add(pdiag, corners[c, j], s * wp.outer(g, g))


# -- the operator ----------------------------------------------------------------------
@wp.kernel
def mass_product(
    mass: wp.array(dtype=float),
    p: wp.array(dtype=wp.vec3),
    cm: float,
    y: wp.array(dtype=wp.vec3),
):
    """y = cm * m p (starts the product)."""
    i = wp.tid()
    y[i] = (cm * mass[i]) * p[i]


@wp.kernel
def spring_product(
    pairs: wp.array(dtype=wp.vec2i),
    n: wp.array(dtype=wp.vec3),
    ks: wp.array(dtype=float),
    kg: wp.array(dtype=float),
    c: wp.array(dtype=float),
    p: wp.array(dtype=wp.vec3),
    ck: float,
    cc: float,
    y: wp.array(dtype=wp.vec3),
):
    """Springs' part of the product (plain array arguments: Warp's CPU code
    specialises them to constant strides, which structs do not get)."""
    t = wp.tid()
    ij = pairs[t]
    u = p[ij[1]] - p[ij[0]]
    f = apply_block(n[t], ck * ks[t] + cc * c[t], ck * kg[t], u)
    wp.atomic_sub(y, ij[0], f)
    wp.atomic_add(y, ij[1], f)


@wp.kernel
def contact_product(
    jac: ContactJac,
    p: wp.array(dtype=wp.vec3),
    ck: float,
    cc: float,
    y: wp.array(dtype=wp.vec3),
):
    t = wp.tid()
    idx = jac.idx[t]
    b = idx[0]
    if b < 0:
        return
    w = jac.w[t]
    u = p[b]
    for k in range(3):
        if idx[k + 1] >= 0:
            u = u - w[k] * p[idx[k + 1]]
    f = apply_block(jac.n[t], ck * jac.kn[t] + cc * jac.cn[t], ck * jac.kt[t] + cc * jac.cf[t], u)
    wp.atomic_add(y, b, f)
    for k in range(3):
        if idx[k + 1] >= 0:
            wp.atomic_sub(y, idx[k + 1], w[k] * f)
    if jac.full[t] != 0:
        for i in range(4):
            if idx[i] >= 0:
                yi = wp.vec3(0.0)
                for j in range(4):
                    if idx[j] >= 0:
                        yi = yi + hess_block(jac, t, i, j) * p[idx[j]]
                wp.atomic_add(y, idx[i], ck * yi)


@wp.kernel
def cell_product(
    corners: wp.array2d(dtype=wp.int32),
    grad: wp.array2d(dtype=wp.vec3),
    kv: wp.array(dtype=float),
    kp: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    ck: float,
    y: wp.array(dtype=wp.vec3),
):
    """Cell volume terms' part of the product: s = sum_i g_i . p_i,
    y_i += ck (K/V0) s g_i; where kp != 0 (``psd`` off) also ck kp (d2V/dx2 p)_i,
    the directional derivative of the volume gradient at x
    (``cells.cell_volume_hessian_product``)."""
    c = wp.tid()
    s = float(0.0)
    for i in range(8):
        s += wp.dot(grad[c, i], p[corners[c, i]])
    a = ck * kv[c] * s
    for i in range(8):
        wp.atomic_add(y, corners[c, i], a * grad[c, i])
    b = ck * kp[c] / 6.0
    if b != 0.0:
        h = cell_volume_hessian_product(cell_positions(corners, c, x), cell_positions(corners, c, p))
        for i in range(8):
            wp.atomic_add(y, corners[c, i], b * h[i])


# -- fill pressure ------------------------------------------------------------------------
@wp.kernel
def volume_gradient(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    offset: int,
    grad: wp.array(dtype=wp.vec3),
):
    """g = dV/dx of the enclosed volume of outward triangles (``pressure.triangle_volume``),
    into the global numbering (vertex + ``offset``); ``grad`` must start at zero."""
    t = wp.tid()
    i = triangles[t, 0]
    j = triangles[t, 1]
    k = triangles[t, 2]
    v, w = triangle_volume(positions[i], positions[j], positions[k])
    g = w / 6.0
    wp.atomic_add(grad, offset + i, g)
    wp.atomic_add(grad, offset + j, g)
    wp.atomic_add(grad, offset + k, g)


@wp.kernel
def pressure_stiffness(volume: wp.array(dtype=float), target_volume: float, bulk_modulus: float,
                       slack_stiffness: int, coefficient: wp.array(dtype=float)):
    """-dp/dV = K / V_target while the fluid pushes (V < V_target), else 0
    (``pressure.fill_rule``): the fill force p g has the stiffness (K / V_target) g g^T
    (its p dg/dx part is dropped). With ``slack_stiffness`` 1 a slack fill takes the
    pushing side's K / V_target too: the energy's curvature jumps from 0 to it at the
    target, and a Newton step from the slack side that crosses it overshoots."""
    p, kp, energy = fill_rule(volume[0], target_volume, bulk_modulus)
    if slack_stiffness != 0:
        kp = bulk_modulus / target_volume
    coefficient[0] = kp


@wp.kernel
def pressure_diagonal(grad: wp.array(dtype=wp.vec3), coefficient: wp.array(dtype=float), ck: float, offset: int,
                      pdiag: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    g = grad[offset + i]
    pdiag[offset + i] = pdiag[offset + i] + (ck * coefficient[0]) * wp.outer(g, g)


@wp.kernel
def volume_dot(grad: wp.array(dtype=wp.vec3), p: wp.array(dtype=wp.vec3), offset: int, s: wp.array(dtype=float)):
    """s[0] += g . p over one body's vertices."""
    i = wp.tid()
    wp.atomic_add(s, 0, wp.dot(grad[offset + i], p[offset + i]))


@wp.kernel
def pressure_product(grad: wp.array(dtype=wp.vec3), s: wp.array(dtype=float), coefficient: wp.array(dtype=float),
                     ck: float, offset: int, y: wp.array(dtype=wp.vec3)):
    """y += ck (K / V_target) g (g . p), with g . p in s[0]."""
    i = wp.tid()
    y[offset + i] = y[offset + i] + (ck * coefficient[0] * s[0]) * grad[offset + i]


# -- preconditioner ---------------------------------------------------------------------
@wp.kernel
def init_diagonal(mass: wp.array(dtype=float), cm: float, pdiag: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    pdiag[i] = (cm * mass[i]) * wp.identity(n=3, dtype=float)


@wp.kernel
def invert_diagonal(pdiag: wp.array(dtype=wp.mat33), mask: wp.array(dtype=float), pinv: wp.array(dtype=wp.mat33)):
    """Block Jacobi: the inverse of each vertex's 3x3 diagonal block (0 where filtered,
    the scalar inverse of the trace where a block is singular)."""
    i = wp.tid()
    if mask[i] == 0.0:
        pinv[i] = wp.mat33(0.0)
        return
    d = pdiag[i]
    det = wp.determinant(d)
    tr = wp.trace(d)
    if wp.abs(det) > 1.0e-12 * tr * tr * tr and tr > 0.0:
        pinv[i] = wp.inverse(d)
    elif tr > 0.0:
        pinv[i] = (3.0 / tr) * wp.identity(n=3, dtype=float)
    else:
        pinv[i] = wp.identity(n=3, dtype=float)
