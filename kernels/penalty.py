"""Penalty forces that remove detected collisions.

Every rule computes a unit direction ``n`` pointing from body A towards the B vertex
(out of A) and an overlap ``delta`` [m]; the force on the B vertex is

    f = (k * delta + c * max(0, -v_n)) * n  +  friction,

v_n = (v_B - v_A) . n the normal relative speed, so damping acts on approach only
and never glues the bodies as they separate. Friction is Coulomb, regularised by a
slip speed v_s so that it is a smooth function of the tangential slip v_t:

    f_t = -mu * f_n * v_t / sqrt(|v_t|^2 + v_s^2).

Body A receives exactly -f (split over several vertices by weights that sum to one),
so the contact forces of a pair always sum to zero (Newton's third law).

Each rule is one ``wp.func`` (``line_rule``, ``normal_rule``, ``plane3_rule`` here,
``pressure.wall_rule`` for a rigid wall) returning a ``ContactRule``: the vertices and
weights, n, the force, the Jacobian data and the elastic energy of one contact. The
force kernels, the energy kernels and the implicit integrator's Jacobian kernels
(``voxcol.kernels.implicit``) all call it, so they cannot drift apart.

The energy is the elastic penalty E = k * taper * delta^2 / 2 [J] at the current n and
taper (damping and friction have none). The elastic force is its gradient with n and
the taper held fixed; where that is the true -dE/dx is said per rule.
"""

import warp as wp

from .contact_query import Contacts, SortedA, closer, slot_position
from .types import Eliminator
from .voxel_grid import Grid, grid_anchor, voxel_coord

wp.set_module_options({"enable_backward": False})


@wp.struct
class Penalty:
    """Parameters of a penalty law."""

    stiffness: float  # k [N/m]
    damping: float  # c [N*s/m], on the approach speed only
    friction: float  # Coulomb coefficient mu [-]
    slip_speed: float  # regularisation v_s of friction [m/s]
    reach: float  # overlap is measured against this distance [m]


@wp.struct
class ContactRule:
    """One contact as a rule sees it: the force kernels scatter ``f``, the Jacobian
    kernels store (n, kn, kt, cn, cf) in a slot, the energy kernels write ``energy``."""

    idx: wp.vec4i  # (b, a0, a1, a2) in the bodies' own numbering; -1 unused; b = -1: no contact
    w: wp.vec3  # weights of a0..a2 (they sum to one; all 0 for a wall): a_k gets -w_k f
    n: wp.vec3  # unit direction out of A (the wall's normal)
    f: wp.vec3  # force on b [N]: elastic, damping and friction
    kn: float  # normal stiffness k * taper [N/m]
    kt: float  # transverse stiffness [N/m]: the line rule's -k (r - d)/d, else 0
    cn: float  # normal damping c * taper [N*s/m], on approach only
    cf: float  # the regularised friction's transverse damping [N*s/m]
    energy: float  # elastic penalty energy [J]


@wp.func
def no_contact() -> ContactRule:
    r = ContactRule()
    r.idx = wp.vec4i(-1, -1, -1, -1)
    return r


@wp.func
def penalty_response(n: wp.vec3, overlap: float, v_rel: wp.vec3, p: Penalty, taper: float) -> ContactRule:
    """The penalty law for direction ``n`` (out of A), ``overlap`` [m], relative
    velocity ``v_rel`` = v_B - v_A [m/s] and a weight ``taper`` in [0, 1] on the
    normal force: the force ``f`` [N] on the B vertex, (kn, cn, cf) of its Jacobian
    with n and the taper held fixed, and the elastic energy k * taper * overlap^2 / 2
    [J]. No vertices yet (``idx`` all -1): the rule sets them where kn > 0."""
    r = no_contact()
    r.n = n
    if overlap <= 0.0 or taper <= 0.0:
        return r
    vn = wp.dot(v_rel, n)
    r.kn = p.stiffness * taper
    fn = p.stiffness * overlap
    if vn < 0.0:
        r.cn = p.damping * taper
        fn = fn - p.damping * vn
    fn = fn * taper
    f = fn * n
    if p.friction > 0.0:
        vt = v_rel - vn * n
        s2 = wp.length_sq(vt)
        r.cf = p.friction * fn / wp.sqrt(s2 + p.slip_speed * p.slip_speed)
        f = f - r.cf * vt
    r.f = f
    r.energy = 0.5 * r.kn * overlap * overlap
    return r


TAPER_BAND = wp.constant(0.25)


@wp.func
def detection_taper(d: float, reach: float) -> float:
    """1 while the partner is nearer than (1 - TAPER_BAND) * reach, falling linearly
    to 0 at reach.

    The plane rules measure depth along a normal, so at the moment a vertex enters
    the detection radius (d = r) its depth r - s is already positive; without the
    taper the force would switch on with a jump, pump energy into every contact
    that flickers on and off, and a resting body would never settle.
    """
    return wp.clamp((reach - d) / (TAPER_BAND * reach), 0.0, 1.0)


@wp.func
def apply_rule(
    r: ContactRule,
    forces_a: wp.array(dtype=wp.vec3),
    forces_b: wp.array(dtype=wp.vec3),
    record_a: wp.array(dtype=wp.vec3),
    record_b: wp.array(dtype=wp.vec3),
):
    """``f`` to the B vertex and -w_k f to each A vertex a_k, into the bodies' forces
    and the records."""
    b = r.idx[0]
    if b < 0:
        return
    wp.atomic_add(forces_b, b, r.f)
    wp.atomic_add(record_b, b, r.f)
    for k in range(3):
        a = r.idx[k + 1]
        if a >= 0:
            fa = -r.w[k] * r.f
            wp.atomic_add(forces_a, a, fa)
            wp.atomic_add(record_a, a, fa)


@wp.func
def line_rule(
    contacts: Contacts,
    t: int,
    positions_a: wp.array(dtype=wp.vec3),
    velocities_a: wp.array(dtype=wp.vec3),
    positions_b: wp.array(dtype=wp.vec3),
    velocities_b: wp.array(dtype=wp.vec3),
    p: Penalty,
) -> ContactRule:
    """The paper's rule for detector pair ``t``: along the line joining the two points,
    n = (x_B - x_A)/d, overlap r - d.

    Energy k (r - d)^2 / 2, a function of the two positions alone: the elastic force
    is exactly -dE/dx on both vertices, and (kn, kt) = (k, -k (r - d)/d) is exactly
    -df_B/dx_B = k n n^T - k (r - d)/d (I - n n^T) (the transverse part is negative,
    a compressed spring's geometric term). A pair at distance 0 has no line and no
    contact (the neighbours' pairs still act).
    """
    if t >= wp.min(contacts.count[0], contacts.pairs.shape[0]):
        return no_contact()
    ab = contacts.pairs[t]
    ia = ab[0]
    ib = ab[1]
    d_vec = positions_b[ib] - positions_a[ia]
    d = wp.length(d_vec)
    if d <= 0.0:
        return no_contact()
    n = d_vec / d
    r = penalty_response(n, p.reach - d, velocities_b[ib] - velocities_a[ia], p, 1.0)
    if r.kn > 0.0:
        r.idx = wp.vec4i(ib, ia, -1, -1)
        r.w = wp.vec3(1.0, 0.0, 0.0)
        r.kt = -p.stiffness * (p.reach - d) / d
    return r


@wp.func
def unit_or_zero(v: wp.vec3) -> wp.vec3:
    n = wp.length(v)
    if n > 0.0:
        return v / n
    return wp.vec3(0.0)



@wp.func
def normal_rule(
    contacts: Contacts,
    t: int,
    positions_a: wp.array(dtype=wp.vec3),
    velocities_a: wp.array(dtype=wp.vec3),
    normals_a: wp.array(dtype=wp.vec3),
    positions_b: wp.array(dtype=wp.vec3),
    velocities_b: wp.array(dtype=wp.vec3),
    vertices_b: wp.array(dtype=wp.int32),
    p: Penalty,
) -> ContactRule:
    """Along A's outward surface normal at the nearest A surface vertex, signed depth,
    for the B vertex ``vertices_b[t]``.

    The nearest surface point is approximated by the nearest surface vertex and its
    area-weighted normal. The depth s = (x_B - x_A) . n is signed: a B vertex that
    went past its partner (s < 0) gets a larger overlap r - s and is pushed back out
    along n, where the line rule would push it further in. The force is weighted by
    ``detection_taper`` of the partner's distance, so it is continuous in time.

    Energy k * taper * (r - s)^2 / 2 with n and the taper held fixed. Exact where the
    taper is 1 (the partner nearer than 0.75 r): the elastic force on B is -dE/dx_B
    and kn n n^T is -df_B/dx_B; the force on the A vertex is -dE/dx_A, even with the
    normals recomputed, since an area-weighted vertex normal is the vector area of its
    closed 1-ring and does not move with the vertex itself. Not exact: n moves with
    the ring's vertices, which get no force; the Jacobian on A's rows (n fixed) misses
    that turning; in the taper band the taper's gradient is left out.
    """
    ia = contacts.nearest[t]
    if ia < 0:
        return no_contact()
    ib = vertices_b[t]
    d_vec = positions_b[ib] - positions_a[ia]
    n = unit_or_zero(normals_a[ia])
    if wp.length_sq(n) == 0.0:
        n = unit_or_zero(d_vec)
        if wp.length_sq(n) == 0.0:
            return no_contact()
    s = wp.dot(d_vec, n)
    taper = detection_taper(wp.length(d_vec), p.reach)
    r = penalty_response(n, p.reach - s, velocities_b[ib] - velocities_a[ia], p, taper)
    if r.kn > 0.0:
        r.idx = wp.vec4i(ib, ia, -1, -1)
        r.w = wp.vec3(1.0, 0.0, 0.0)
    return r


@wp.func
def plane3_frame(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    a: SortedA,
    positions_a: wp.array(dtype=wp.vec3),
    normals_a: wp.array(dtype=wp.vec3),
    x: wp.vec3,
):
    """The plane3 rule's frame for a B vertex at ``x``: the three A vertices nearest
    to it in its voxel and the 26 around it (ids, -1 where fewer), the barycentric
    weights of its projection on their plane, and the plane's unit normal turned to
    agree with their outward normals (zero when no direction can be had).

    Shared by the force kernel and the implicit integrator's Jacobian, which must
    see the same vertices, weights and normal.
    """
    c = voxel_coord(grid, grid_anchor(bounds), x)
    if c[0] < 0:
        return wp.vec3i(-1, -1, -1), wp.vec3(0.0), wp.vec3(0.0)
    nx = grid.dims[0]
    ny = grid.dims[1]
    nz = grid.dims[2]
    i0 = wp.max(c[0] - 1, 0)
    i1 = wp.min(c[0] + 1, nx - 1)
    b0 = int(-1)
    b1 = int(-1)
    b2 = int(-1)
    d0 = float(0.0)
    d1 = float(0.0)
    d2 = float(0.0)
    for k in range(wp.max(c[2] - 1, 0), wp.min(c[2] + 2, nz)):
        for j in range(wp.max(c[1] - 1, 0), wp.min(c[1] + 2, ny)):
            row = nx * (j + ny * k)
            start = a.offsets[row + i0]
            end = a.offsets[row + i1] + a.counts[row + i1]
            for s in range(start, end):
                e = wp.length_sq(x - slot_position(a, positions_a, s))
                ia = a.index[s]
                if closer(e, ia, d2, b2):
                    if closer(e, ia, d1, b1):
                        b2 = b1
                        d2 = d1
                        if closer(e, ia, d0, b0):
                            b1 = b0
                            d1 = d0
                            b0 = ia
                            d0 = e
                        else:
                            b1 = ia
                            d1 = e
                    else:
                        b2 = ia
                        d2 = e
    if b0 < 0:
        return wp.vec3i(-1, -1, -1), wp.vec3(0.0), wp.vec3(0.0)
    p0 = positions_a[b0]
    w0 = float(1.0)
    w1 = float(0.0)
    w2 = float(0.0)
    n_sum = normals_a[b0]
    n = wp.vec3(0.0)
    if b2 >= 0:
        p1 = positions_a[b1]
        p2 = positions_a[b2]
        n_sum = n_sum + normals_a[b1] + normals_a[b2]
        e1 = p1 - p0
        e2 = p2 - p0
        area = wp.cross(e1, e2)
        scale = wp.max(wp.length_sq(e1), wp.length_sq(e2))
        w0 = 1.0 / 3.0
        w1 = 1.0 / 3.0
        w2 = 1.0 / 3.0
        if wp.length(area) > 1.0e-6 * scale:
            n = wp.normalize(area)
            if wp.dot(n, n_sum) < 0.0:
                n = -n
            # Barycentric weights of B's projection: the reaction on A then has its
            # resultant at the contact point, so it adds no spurious torque to A's
            # surface patch (equal thirds would act at the centroid and twist it).
            # Negative weights are clamped, so no A vertex is pulled towards B, and
            # renormalised, so the three shares still sum to the full reaction.
            q = x - wp.dot(x - p0, n) * n - p0
            d00 = wp.dot(e1, e1)
            d01 = wp.dot(e1, e2)
            d11 = wp.dot(e2, e2)
            d20 = wp.dot(q, e1)
            d21 = wp.dot(q, e2)
            den = d00 * d11 - d01 * d01
            if den > 0.0:
                v = (d11 * d20 - d01 * d21) / den
                u = (d00 * d21 - d01 * d20) / den
                w1 = wp.max(v, 0.0)
                w2 = wp.max(u, 0.0)
                w0 = wp.max(1.0 - v - u, 0.0)
                total = w0 + w1 + w2
                if total > 0.0:
                    w0 = w0 / total
                    w1 = w1 / total
                    w2 = w2 / total
                else:
                    w0 = 1.0 / 3.0
                    w1 = 1.0 / 3.0
                    w2 = 1.0 / 3.0
    if wp.length_sq(n) == 0.0:
        n = unit_or_zero(n_sum)
        if wp.length_sq(n) == 0.0:
            n = unit_or_zero(x - p0)
    return wp.vec3i(b0, b1, b2), wp.vec3(w0, w1, w2), n


@wp.func
def plane3_rule(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    a: SortedA,
    contacts: Contacts,
    t: int,
    positions_a: wp.array(dtype=wp.vec3),
    velocities_a: wp.array(dtype=wp.vec3),
    normals_a: wp.array(dtype=wp.vec3),
    positions_b: wp.array(dtype=wp.vec3),
    velocities_b: wp.array(dtype=wp.vec3),
    vertices_b: wp.array(dtype=wp.int32),
    p: Penalty,
) -> ContactRule:
    """The paper's rule for the inflating implant, for the B vertex ``vertices_b[t]``.

    Direction: the normal of the plane through the three A vertices nearest to the B
    vertex in its voxel and the 26 around it (``plane3_frame``), turned to agree with
    the sum of their outward vertex normals (a triangle's winding says nothing about
    which side is out). Signed depth along it and the taper, as in ``normal_rule``.
    Fewer than three A vertices there, or a degenerate triangle, fall back to that
    normal sum as the direction. The reaction goes to the three by the barycentric
    weights of B's projection.

    Energy k * taper * g^2 / 2 of the overlap g = r - n . (x_B - x_a0), n the plane's
    normal at the current positions (on the plane, n . x_a0 = n . sum w_k x_ak).
    Exact where the taper is 1: B's elastic force is -dE/dx_B (n does not depend on
    x_B) and kn n n^T is -df_B/dx_B; where B projects inside the triangle (no weight
    clamped) A's forces -w_k f are -dE/dx_ak as well, n turning with A included (the
    distance to a plane has the gradient -w_k n in its vertices). Not exact: A's
    forces where a weight is clamped, and A's rows of the Jacobian (n, w held fixed).
    """
    if contacts.nearest[t] < 0:
        return no_contact()
    ib = vertices_b[t]
    x = positions_b[ib]
    ids, w, n = plane3_frame(grid, bounds, a, positions_a, normals_a, x)
    if ids[0] < 0 or wp.length_sq(n) == 0.0:
        return no_contact()
    b0 = ids[0]
    b1 = ids[1]
    b2 = ids[2]
    w0 = w[0]
    w1 = w[1]
    w2 = w[2]
    p0 = positions_a[b0]
    v_a = w0 * velocities_a[b0]
    if b2 >= 0:
        v_a = v_a + w1 * velocities_a[b1] + w2 * velocities_a[b2]
    depth = wp.dot(x - p0, n)
    taper = detection_taper(wp.length(x - positions_a[contacts.nearest[t]]), p.reach)
    r = penalty_response(n, p.reach - depth, velocities_b[ib] - v_a, p, taper)
    if r.kn > 0.0:
        r.idx = wp.vec4i(ib, b0, -1, -1)
        r.w = wp.vec3(1.0, 0.0, 0.0)
        if b2 >= 0:
            r.idx = wp.vec4i(ib, b0, b1, b2)
            r.w = wp.vec3(w0, w1, w2)
    return r


# -- one kernel per purpose for every pair rule ---------------------------------------
@wp.struct
class PairArrays:
    """What the pair rules read, passed to their kernels as one argument: the
    detector's contacts, both bodies' positions and velocities, A's outward vertex
    normals (normal, plane3), B's surface vertices (normal, plane3), the voxel grid,
    its bounds and A's sorted vertices (plane3), and the penalty law. A rule ignores
    the fields it does not read (they may be left empty)."""

    contacts: Contacts
    positions_a: wp.array(dtype=wp.vec3)
    velocities_a: wp.array(dtype=wp.vec3)
    normals_a: wp.array(dtype=wp.vec3)
    positions_b: wp.array(dtype=wp.vec3)
    velocities_b: wp.array(dtype=wp.vec3)
    vertices_b: wp.array(dtype=wp.int32)
    grid: Grid
    bounds: wp.array(dtype=wp.vec3)
    sorted_a: SortedA
    p: Penalty


@wp.func
def pair_rule(kind: int, q: PairArrays, t: int) -> ContactRule:
    """The rule ``kind`` (``types.Eliminator``) for thread ``t``: a detector pair
    (LINE) or a B surface vertex (PLANE3, NORMAL)."""
    if kind == Eliminator.LINE:
        return line_rule(q.contacts, t, q.positions_a, q.velocities_a, q.positions_b, q.velocities_b, q.p)
    if kind == Eliminator.NORMAL:
        return normal_rule(q.contacts, t, q.positions_a, q.velocities_a, q.normals_a, q.positions_b,
                           q.velocities_b, q.vertices_b, q.p)
    return plane3_rule(q.grid, q.bounds, q.sorted_a, q.contacts, t, q.positions_a, q.velocities_a, q.normals_a,
                       q.positions_b, q.velocities_b, q.vertices_b, q.p)


@wp.kernel
def pair_forces(
    kind: int,
    q: PairArrays,
    forces_a: wp.array(dtype=wp.vec3),
    forces_b: wp.array(dtype=wp.vec3),
    record_a: wp.array(dtype=wp.vec3),
    record_b: wp.array(dtype=wp.vec3),
):
    """``pair_rule``'s forces into both bodies and the records (line: launched over the
    pair capacity, threads past the pair count have no contact; plane rules: one B
    surface vertex per thread)."""
    apply_rule(pair_rule(kind, q, wp.tid()), forces_a, forces_b, record_a, record_b)


@wp.kernel
def pair_energy(kind: int, q: PairArrays, energy: wp.array(dtype=float)):
    """Each thread's elastic contact energy [J] into ``energy`` (0 where none)."""
    t = wp.tid()
    energy[t] = pair_rule(kind, q, t).energy
