"""Vertex-triangle contact at the surfaces ("surface" eliminator).

A query vertex x (of one body) is tested against the surface triangles of the other
body, found through the pair's voxel grid: the triangle body's surface vertices are
counting-sorted into it, and every triangle incident to a vertex within the reach

    rho = band + R,   R = max over the triangles with a corner in the grid (the only
                      ones a query can find) of min(circumradius, 2/3 longest edge)

of x is a candidate. R bounds how far a point of a triangle can be from the nearest
of its corners (the circumradius for any triangle; 2/3 of the longest edge from the
largest barycentric weight, which is >= 1/3), so a triangle within ``band`` of x
always has a corner within rho: the search is complete. R is measured on the
device from the current positions at every detection.

The closest point q on the closest triangle (unsigned distance, ties to the lower
triangle index) gives the signed distance d = s |x - q|: s from the triangle's
normal when q is in the face interior, from the angle-weighted pseudo-normal of the
vertex or the sum of the two face normals of the edge when q is on one (Baerentzen
and Aanaes), which orients every point near the surface correctly.

The penalty is C2 in the gap g = delta - d (delta the contact thickness):

    f(g) = k g^2 / (2 delta)          0 <= g <= delta
         = k (g - delta / 2)          g > delta (the vertex went past the surface)
    E(g) = k g^3 / (6 delta),  resp.  k delta^2 / 6 + k delta (g - delta) / 2 + k (g - delta)^2 / 2

(f = dE/dg is C1, its slope k min(g/delta, 1)), plus damping c min(g/delta, 1) on the
approach speed only and regularised Coulomb friction on the normal force. The
force f n acts on the query vertex and -w_k f n on the triangle's corners, w the
barycentric weights of q: forces and torques about any point sum to zero.
"""

import warp as wp

from .contact_query import SortedA, closer, slot_position
from .geometry import REGION_EDGE, REGION_FACE, REGION_VERTEX, closest_on_triangle, triangle_distance_sq
from .implicit import ContactJac, write_rule
from .penalty import ContactRule
from .voxel_grid import Grid, grid_anchor

wp.set_module_options({"enable_backward": False})



@wp.struct
class SurfaceLaw:
    """Parameters of the surface penalty."""

    stiffness: float  # k [N/m]: the slope of the force past full penetration of delta
    damping: float  # c [N*s/m], on the approach speed, ramped in with g/delta
    friction: float  # Coulomb mu [-]
    slip_speed: float  # its regularisation v_s [m/s]
    thickness: float  # delta [m]


@wp.struct
class TriangleSide:
    """The body whose triangles are tested: its triangles (body numbering) and, per
    vertex, the CSR list of its incident triangles."""

    triangles: wp.array(dtype=wp.vec3i)
    incident_offsets: wp.array(dtype=wp.int32)  # [num_vertices + 1]
    incident: wp.array(dtype=wp.int32)


@wp.struct
class Hits:
    """Per query vertex: the closest triangle within the band (-1 if none), the
    barycentric weights of the closest point, the unit normal (out of the triangle
    body, towards the query side), the signed distance d [m] and the region of the
    closest point (``geometry.REGION_*``: which feature d is the distance to, what
    the exact Hessian of ``surface_hessian`` differentiates)."""

    triangle: wp.array(dtype=wp.int32)
    w: wp.array(dtype=wp.vec3)
    n: wp.array(dtype=wp.vec3)
    d: wp.array(dtype=float)
    region: wp.array(dtype=wp.int32)


@wp.func
def face_normal(x: wp.array(dtype=wp.vec3), tri: wp.vec3i) -> wp.vec3:
    """Unit normal of a counter-clockwise (outward) triangle, or zero if degenerate."""
    n = wp.cross(x[tri[1]] - x[tri[0]], x[tri[2]] - x[tri[0]])
    length = wp.length(n)
    if length > 0.0:
        return n / length
    return wp.vec3(0.0)


@wp.func
def corner_angle(x: wp.array(dtype=wp.vec3), tri: wp.vec3i, j: int) -> float:
    """Interior angle [rad] of triangle ``tri`` at its vertex j (0 if j is not one)."""
    k = int(-1)
    for m in range(3):
        if tri[m] == j:
            k = m
    if k < 0:
        return 0.0
    e1 = x[tri[(k + 1) % 3]] - x[j]
    e2 = x[tri[(k + 2) % 3]] - x[j]
    return wp.atan2(wp.length(wp.cross(e1, e2)), wp.dot(e1, e2))


@wp.func
def has_vertex(tri: wp.vec3i, j: int) -> bool:
    return tri[0] == j or tri[1] == j or tri[2] == j


@wp.func
def pseudo_normal(side: TriangleSide, x: wp.array(dtype=wp.vec3), t: int, region: int) -> wp.vec3:
    """Unnormalised pseudo-normal of the feature of triangle t that holds the closest
    point: the face normal, the sum of the face normals at an edge, or the angle-
    weighted sum at a vertex."""
    tri = side.triangles[t]
    if region == REGION_FACE:
        return face_normal(x, tri)
    if region >= REGION_VERTEX:
        j = tri[region - REGION_VERTEX]
        n = wp.vec3(0.0)
        for s in range(side.incident_offsets[j], side.incident_offsets[j + 1]):
            u = side.triangles[side.incident[s]]
            n = n + corner_angle(x, u, j) * face_normal(x, u)
        return n
    k = region - REGION_EDGE
    i = tri[(k + 1) % 3]
    j = tri[(k + 2) % 3]
    n = wp.vec3(0.0)
    for s in range(side.incident_offsets[i], side.incident_offsets[i + 1]):
        u = side.triangles[side.incident[s]]
        if has_vertex(u, j):
            n = n + face_normal(x, u)
    return n


@wp.kernel
def reset_reach(reach: wp.array(dtype=float), band: float):
    reach[0] = band


@wp.func
def triangle_reach(side: TriangleSide, x: wp.array(dtype=wp.vec3), t: int) -> float:
    """R_t = min(circumradius, 2/3 longest edge) of triangle t at the current
    positions [m]: the farthest a point of it can be from its nearest corner."""
    tri = side.triangles[t]
    a = x[tri[1]] - x[tri[0]]
    b = x[tri[2]] - x[tri[1]]
    c = x[tri[0]] - x[tri[2]]
    la = wp.length(a)
    lb = wp.length(b)
    lc = wp.length(c)
    r = (2.0 / 3.0) * wp.max(la, wp.max(lb, lc))
    area2 = wp.length(wp.cross(a, c))
    if area2 > 0.0:
        r = wp.min(r, la * lb * lc / (2.0 * area2))
    return r


@wp.kernel
def accumulate_reach(side: TriangleSide, x: wp.array(dtype=wp.vec3), band: float, reach: wp.array(dtype=float)):
    """reach[0] = max(reach[0], band + R_t) over every triangle t."""
    t = wp.tid()
    wp.atomic_max(reach, 0, band + triangle_reach(side, x, t))


@wp.kernel
def accumulate_reach_in_grid(
    side: TriangleSide,
    x: wp.array(dtype=wp.vec3),
    cell_of: wp.array(dtype=wp.int32),
    vertices: wp.array(dtype=wp.int32),
    band: float,
    reach: wp.array(dtype=float),
):
    """reach[0] = max(reach[0], band + R_t) over the triangles incident to a listed
    vertex that was sorted into the grid (``cell_of`` >= 0): the only triangles a query
    can find, since it finds them through such corners."""
    t = wp.tid()
    if cell_of[t] < 0:
        return
    v = vertices[t]
    r = float(0.0)
    for e in range(side.incident_offsets[v], side.incident_offsets[v + 1]):
        r = wp.max(r, triangle_reach(side, x, side.incident[e]))
    wp.atomic_max(reach, 0, band + r)


@wp.func
def floor_coord(grid: Grid, anchor: wp.vec3, x: wp.vec3, axis: int) -> int:
    """Formula (1) on one axis, clamped to [-1, dims] (so it fits an int)."""
    f = wp.floor((x[axis] - anchor[axis]) * grid.inv_voxel) + float(grid.shift[axis])
    f = wp.clamp(f, -1.0, float(grid.dims[axis]))
    return int(f)


@wp.func
def signed_hit(x: wp.vec3, pa: wp.vec3, pb: wp.vec3, pc: wp.vec3, side: TriangleSide,
               positions_t: wp.array(dtype=wp.vec3), tri_id: int):
    """The contact of x with triangle ``tri_id`` (corners pa, pb, pc): the weights w of
    its closest point q, the region, the unit normal n and the signed distance d [m]
    (module docstring), and False where a degenerate face gives no direction.

    In the face region (and at d = 0) n is the (pseudo-)normal and d = (x - q) . n;
    on an edge or a corner n = +-(x - q)/|x - q|, signed by the pseudo-normal. Every
    feature's n, d and w depend on the feature alone, not on which of the triangles
    sharing it was picked, so a tie between neighbours gives one force."""
    w, region = closest_on_triangle(x, pa, pb, pc)
    q = w[0] * pa + w[1] * pb + w[2] * pc
    pn = pseudo_normal(side, positions_t, tri_id, region)
    r = x - q
    dist = wp.length(r)
    n = wp.vec3(0.0)
    d = float(0.0)
    if region == REGION_FACE or dist == 0.0:
        n = pn
        if wp.length_sq(n) == 0.0:
            return w, region, n, d, False
        n = wp.normalize(n)
        d = wp.dot(r, n)
    else:
        n = r / dist
        d = dist
        if wp.dot(r, pn) < 0.0:
            n = -n
            d = -dist
    return w, region, n, d, True


@wp.kernel
def surface_query(
    grid: Grid,
    bounds: wp.array(dtype=wp.vec3),
    sorted_side: SortedA,
    side: TriangleSide,
    positions_t: wp.array(dtype=wp.vec3),
    positions_q: wp.array(dtype=wp.vec3),
    vertices_q: wp.array(dtype=wp.int32),
    reach: wp.array(dtype=float),
    band: float,
    hits: Hits,
):
    """One query vertex per thread: its closest triangle within ``band`` [m] and the
    signed distance, normal and weights (``Hits``); -1 when none is within the band.

    Visits the voxels overlapping the cube of half-width reach[0] around x (clamped
    to the grid, so a query outside the grid still finds triangles inside it) and
    the incident triangles of every triangle-body vertex within reach[0] of x.
    """
    t = wp.tid()
    hits.triangle[t] = -1
    x = positions_q[vertices_q[t]]
    rho = reach[0]
    anchor = grid_anchor(bounds)
    lo = wp.vec3i(0)
    hi = wp.vec3i(0)
    for axis in range(3):
        lo[axis] = wp.max(floor_coord(grid, anchor, x - wp.vec3(rho), axis), 0)
        hi[axis] = wp.min(floor_coord(grid, anchor, x + wp.vec3(rho), axis), grid.dims[axis] - 1)
        if lo[axis] > hi[axis]:
            return
    rho2 = rho * rho
    best = int(-1)
    best_d2 = float(band * band)
    nx = grid.dims[0]
    ny = grid.dims[1]
    for k in range(lo[2], hi[2] + 1):
        for j in range(lo[1], hi[1] + 1):
            row = nx * (j + ny * k)
            start = sorted_side.offsets[row + lo[0]]
            end = sorted_side.offsets[row + hi[0]] + sorted_side.counts[row + hi[0]]
            for s in range(start, end):
                if wp.length_sq(x - slot_position(sorted_side, positions_t, s)) > rho2:
                    continue
                v = sorted_side.index[s]
                for e in range(side.incident_offsets[v], side.incident_offsets[v + 1]):
                    tri_id = side.incident[e]
                    if tri_id == best:
                        continue
                    tri = side.triangles[tri_id]
                    d2 = triangle_distance_sq(x, positions_t[tri[0]], positions_t[tri[1]], positions_t[tri[2]])
                    # Within the band (inclusive), then the strict (d2, index) order.
                    if d2 <= band * band and (best < 0 or closer(d2, tri_id, best_d2, best)):
                        best = tri_id
                        best_d2 = d2
    if best < 0:
        return
    tri = side.triangles[best]
    w, region, n, d, ok = signed_hit(x, positions_t[tri[0]], positions_t[tri[1]], positions_t[tri[2]],
                                     side, positions_t, best)
    if not ok:
        return  # a degenerate face: no direction to push along
    hits.triangle[t] = best
    hits.w[t] = w
    hits.n[t] = n
    hits.d[t] = d
    hits.region[t] = region


@wp.func
def gap_force(g: float, law: SurfaceLaw) -> float:
    """f(g) [N] of the module docstring (0 for g <= 0)."""
    if g <= 0.0:
        return 0.0
    if g <= law.thickness:
        return law.stiffness * g * g / (2.0 * law.thickness)
    return law.stiffness * (g - 0.5 * law.thickness)


@wp.func
def gap_energy(g: float, law: SurfaceLaw) -> float:
    """E(g) [J] of the module docstring (0 for g <= 0)."""
    k = law.stiffness
    delta = law.thickness
    if g <= 0.0:
        return 0.0
    if g <= delta:
        return k * g * g * g / (6.0 * delta)
    e = g - delta
    return k * delta * delta / 6.0 + 0.5 * k * delta * e + 0.5 * k * e * e


@wp.func
def ramp(g: float, law: SurfaceLaw) -> float:
    """min(g/delta, 1), clamped at 0: df/dg / k and the damping's ramp."""
    return wp.clamp(g / law.thickness, 0.0, 1.0)


@wp.func
def corner_velocity(v: wp.array(dtype=wp.vec3), tri: wp.vec3i, w: wp.vec3) -> wp.vec3:
    return w[0] * v[tri[0]] + w[1] * v[tri[1]] + w[2] * v[tri[2]]


@wp.func
def normal_force(g: float, vn: float, law: SurfaceLaw) -> float:
    fn = gap_force(g, law)
    if vn < 0.0:
        fn = fn - law.damping * ramp(g, law) * vn
    return fn


@wp.func
def hit_gap(hits: Hits, law: SurfaceLaw, t: int) -> float:
    """g = delta - d of query t [m], 0 without a hit."""
    if hits.triangle[t] < 0:
        return 0.0
    return law.thickness - hits.d[t]


@wp.func
def friction_damping(law: SurfaceLaw, fn: float, vt: wp.vec3) -> float:
    """mu f_n / sqrt(|v_t|^2 + v_s^2) [N*s/m]: the regularised Coulomb friction is
    -that * v_t, and that is its transverse damping in the Jacobian."""
    if law.friction <= 0.0:
        return 0.0
    return law.friction * fn / wp.sqrt(wp.length_sq(vt) + law.slip_speed * law.slip_speed)


@wp.func
def contact_force(g: float, n: wp.vec3, v_rel: wp.vec3, law: SurfaceLaw) -> wp.vec3:
    """The force [N] on the query vertex of a contact with gap g [m], normal n and
    relative velocity v_rel [m/s]: f_n n (penalty and damping) plus friction; its
    triangle's corners take -w_k of it."""
    vn = wp.dot(v_rel, n)
    fn = normal_force(g, vn, law)
    return fn * n - friction_damping(law, fn, v_rel - vn * n) * (v_rel - vn * n)


@wp.kernel
def surface_forces(
    hits: Hits,
    side: TriangleSide,
    vertices_q: wp.array(dtype=wp.int32),
    positions_q: wp.array(dtype=wp.vec3),
    velocities_q: wp.array(dtype=wp.vec3),
    velocities_t: wp.array(dtype=wp.vec3),
    law: SurfaceLaw,
    forces_q: wp.array(dtype=wp.vec3),
    forces_t: wp.array(dtype=wp.vec3),
    record_q: wp.array(dtype=wp.vec3),
    record_t: wp.array(dtype=wp.vec3),
):
    """The penalty of each query vertex with a hit: f n (+ friction) on it, -w_k of
    that on its triangle's corners."""
    t = wp.tid()
    g = hit_gap(hits, law, t)
    if g <= 0.0:
        return
    iq = vertices_q[t]
    tri = side.triangles[hits.triangle[t]]
    w = hits.w[t]
    n = hits.n[t]
    f = contact_force(g, n, velocities_q[iq] - corner_velocity(velocities_t, tri, w), law)
    wp.atomic_add(forces_q, iq, f)
    wp.atomic_add(record_q, iq, f)
    for k in range(3):
        wp.atomic_sub(forces_t, tri[k], w[k] * f)
        wp.atomic_sub(record_t, tri[k], w[k] * f)


@wp.kernel
def surface_energies(hits: Hits, law: SurfaceLaw, out: wp.array(dtype=float)):
    """Per query vertex: E(delta - d) [J] (0 without a hit)."""
    t = wp.tid()
    out[t] = gap_energy(hit_gap(hits, law, t), law)


@wp.func
def fixed_normal_rule(hits: Hits, side: TriangleSide, vertices_q: wp.array(dtype=wp.int32),
                      velocities_q: wp.array(dtype=wp.vec3), velocities_t: wp.array(dtype=wp.vec3), law: SurfaceLaw,
                      t: int, g: float) -> ContactRule:
    """Query t's contact (gap g > 0 [m]) as a slot rule in body numbering: vertices,
    weights, normal, kn = f'(g) = k min(g/delta, 1), damping c min(g/delta, 1) on
    approach, friction's transverse damping."""
    iq = vertices_q[t]
    tri = side.triangles[hits.triangle[t]]
    w = hits.w[t]
    v_rel = velocities_q[iq] - corner_velocity(velocities_t, tri, w)
    n = hits.n[t]
    vn = wp.dot(v_rel, n)
    kn = law.stiffness * ramp(g, law)
    cn = float(0.0)
    if vn < 0.0:
        cn = law.damping * ramp(g, law)
    cf = friction_damping(law, normal_force(g, vn, law), v_rel - vn * n)
    r = ContactRule()
    r.idx = wp.vec4i(iq, tri[0], tri[1], tri[2])
    r.w = w
    r.n = n
    r.kn = kn
    r.cn = cn
    r.cf = cf
    return r


@wp.kernel
def surface_jacobians(
    hits: Hits,
    side: TriangleSide,
    vertices_q: wp.array(dtype=wp.int32),
    velocities_q: wp.array(dtype=wp.vec3),
    velocities_t: wp.array(dtype=wp.vec3),
    law: SurfaceLaw,
    offset_q: int,
    offset_t: int,
    base: int,
    ck: float,
    cc: float,
    jac: ContactJac,
    pdiag: wp.array(dtype=wp.mat33),
):
    """The Jacobian of ``surface_forces`` with n and w held fixed over the step:
    d = n . (x_q - sum w_k x_k) + const, so -df/dx = f'(g) J^T n n^T J with
    f'(g) = k min(g/delta, 1); damping c min(g/delta, 1) n n^T on approach; friction
    as the penalty rules (transverse damping mu f_n / sqrt(|v_t|^2 + v_s^2))."""
    t = wp.tid()
    slot = base + t
    jac.idx[slot] = wp.vec4i(-1, -1, -1, -1)
    g = hit_gap(hits, law, t)
    if g <= 0.0:
        return
    write_rule(jac, slot, fixed_normal_rule(hits, side, vertices_q, velocities_q, velocities_t, law, t, g),
               offset_q, offset_t, 0.0, ck, cc, pdiag)


@wp.kernel
def max_displacement(
    positions: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.int32),
    previous: wp.array(dtype=wp.vec3),
    largest: wp.array(dtype=float),
):
    """largest[0] = max(largest[0], |x - previous|) over the listed vertices, then
    previous = x: the motion between two detections [m]."""
    t = wp.tid()
    x = positions[vertices[t]]
    wp.atomic_max(largest, 0, wp.length(x - previous[t]))
    previous[t] = x


@wp.kernel
def copy_listed(positions: wp.array(dtype=wp.vec3), vertices: wp.array(dtype=wp.int32),
                out: wp.array(dtype=wp.vec3)):
    t = wp.tid()
    out[t] = positions[vertices[t]]


@wp.kernel
def count_within(hits: Hits, thickness: float, count: wp.array(dtype=wp.int32)):
    """count[0] += 1 for each query vertex closer than ``thickness`` [m] to the surface."""
    t = wp.tid()
    if hits.triangle[t] >= 0 and hits.d[t] < thickness:
        wp.atomic_add(count, 0, 1)
