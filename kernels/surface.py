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

Creases (the blend, ``SurfaceLaw.crease_blend``). Near a concave part of the surface
the distance of a vertex to the surface can have two local minima: on two faces over a
concave edge (the vertex in both face regions), on two faces that share only a vertex,
on two edges over ridges that meet at a vertex, or on a face and such an edge. The
closest one switches where they tie, where the energy E(delta - min(d_a, d_b)) has a
kink and the force jumps by f |n_a - n_b|. At rest a vertex sits on that kink, so no
force tolerance below the jump can be met (measured: the quasi-static load steps that
stall). With the blend, such a vertex takes

    E = (1 - beta) E_a + beta E_b,   beta = B'^2 / (B_a^2 + B'^2),   B = s - d,
    B' = rho(d_a) rho(d_b) B_b,

s the height of the saddle between the two minima, the lowest pass from one to the
other (``crease_partner``: over the fans of the closest triangle's corners, crossing
from a triangle to its neighbour costs the distance to their shared edge, and no path
inside a triangle rises above its ends, the distance being convex along a segment; for
two faces across their edge it is the distance to that edge, for two edges through a
vertex p the distance to p or to an edge between them). B is how far each minimum lies
below the saddle, so beta is 1/2 on the tie and 0 where the far minimum merges into
the saddle and vanishes (B_b = 0, with its gradient: E is C1 there, and smooth across the
tie). rho (``outside_ramp``) is 0 for d <= 0, 1 from delta/4 to delta and 0 again from 2
delta: the blend acts between minima that both lie outside (a vertex over a fold can be
in the face region of a far face whose plane it is behind: measured on implant_inflate,
2.2 mm behind, beta 1e-5 but E_b 1e5 times E_a, a spurious push that stalled its load
steps) and that both carry a contact. Of several candidates the one with the largest
beta is the partner. B is computed as |r x n|^2 / (s + d) (``barrier``, r from the
saddle point) where the saddle lies in the minimum's plane or on its edge's line, which
keeps its digits at a shallow crease where s - d loses them all, and d_b as
d_a + B_a - B_b, consistent with them. What the blend does not cover: a minimum at a
vertex (a convex corner), a minimum outside the fans of the closest triangle's corners,
a query whose fans hold more than ``RING`` triangles (it takes no partner; none do on
the bundled scenes' surfaces, at most 23, but a checkerboard of cells, meeting at edges
and corners only, reaches 51), and three minima at once (it pairs the closest with one;
where a third takes the partner's place the energy steps by beta (E_b - E_c): measured 1e-13 J, 6e-6 of E, at
the press's corner of ``tests/test_crease_blend.py``, 5.8 um off the tie). The force is -grad E exactly
(``crease_force``): the two contacts' forces weighted, plus (E_a - E_b) grad beta along
grad d_a, grad d_b and grad s, each a force along a line through the query vertex
balanced by its feature's corners (an edge minimum's: its two ends; the saddle's: its
edge's ends), so forces and torques still sum to zero. Anywhere else (a vertex over one
face, an edge or a corner, every convex crease from outside) beta = 0 and the rule is
the closest triangle's, bit for bit.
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
    crease_blend: int  # 1: blend the two faces of a crease (module docstring), 0: the closest triangle alone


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
    # The crease partner (``crease_partner``; alt = -1 without one): a second local minimum
    # of the distance near the closest one, on a triangle of the fans of the closest
    # triangle's corners (its face or, over a ridge, one of its edges: alt_region), its
    # weights, normal and signed distance, and the saddle between the two minima, a point
    # on an edge of that neighbourhood (not necessarily one the two triangles share: its
    # two vertices, the parameter t of the point from edge[0], the unit direction m from
    # it to the query vertex and the saddle's height s [m]).
    alt: wp.array(dtype=wp.int32)
    alt_w: wp.array(dtype=wp.vec3)
    alt_n: wp.array(dtype=wp.vec3)
    alt_d: wp.array(dtype=float)
    alt_edge: wp.array(dtype=wp.vec2i)
    alt_t: wp.array(dtype=float)
    alt_m: wp.array(dtype=wp.vec3)
    alt_s: wp.array(dtype=float)
    alt_ba: wp.array(dtype=float)  # the barriers B_a = s - d_a, B_b = s - d_b [m] (``crease_partner``)
    alt_bb: wp.array(dtype=float)
    alt_region: wp.array(dtype=wp.int32)  # the partner's closest region: its face, or an edge over a ridge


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


@wp.func
def edge_neighbour(side: TriangleSide, t: int, i: int, j: int) -> int:
    """The triangle other than t with the edge (i, j), -1 on an open boundary."""
    found = int(-1)
    for e in range(side.incident_offsets[i], side.incident_offsets[i + 1]):
        u = side.incident[e]
        if u != t and has_vertex(side.triangles[u], j):
            found = u
    return found


@wp.func
def outside_ramp(d: float, law: SurfaceLaw):
    """(rho, drho/dd) [-, 1/m]: 0 for d <= 0, 1 from d = delta/4 to delta, a smoothstep
    between, and back down to 0 at 2 delta (the detection band): the blend acts only
    between minima that both lie outside the triangle body, and never with a minimum
    whose contact carries no energy (d > delta) but whose weight would still scale the
    closest one's (the neighbourhood's far faces, up to 4.6 mm off on implant_inflate),
    nor with one that the search stops finding as the closest triangle changes."""
    e = 0.25 * law.thickness
    if d <= 0.0:
        return 0.0, 0.0
    if d >= 2.0 * law.thickness:
        return 0.0, 0.0
    if d > law.thickness:
        v = 2.0 - d / law.thickness
        return v * v * (3.0 - 2.0 * v), -6.0 * v * (1.0 - v) / law.thickness
    if d >= e:
        return 1.0, 0.0
    u = d / e
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u) / e


@wp.func
def crease_weights(d_a: float, d_b: float, b_a: float, b_b: float, law: SurfaceLaw):
    """The blend of a crease (module docstring) from the signed distances d_a, d_b [m]
    to the closest minimum and its partner and their barriers B_a = s - d_a, B_b = s - d_b
    [m] (s the saddle's height, the lowest pass between them, ``crease_partner``; for two
    faces across their edge the distance to it): (beta, k_s, k_a, k_b) with
    grad beta = k_s grad s + k_a grad d_a + k_b grad d_b.
    beta = B'^2 / (B_a^2 + B'^2), B_a = s - d_a, B' = rho(d_a) rho(d_b) (s - d_b): 0 unless
    both minima are outside (a vertex behind a far face's plane, over a fold, is no
    crease), C1 as either leaves."""
    rho_a, drho_a = outside_ramp(d_a, law)
    rho_b, drho_b = outside_ramp(d_b, law)
    bp = rho_a * rho_b * b_b
    den = b_a * b_a + bp * bp
    if bp <= 0.0 or den <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    beta = bp * bp / den
    c = 2.0 * (b_a / den) * (bp / den)  # grad beta = c (B_a grad B' - B' grad B_a); den^2 would underflow
    k_s = c * rho_a * rho_b * (b_a - b_b)
    k_a = c * b_b * rho_b * (rho_a + b_a * drho_a)
    k_b = c * b_a * rho_a * (b_b * drho_b - rho_b)
    return beta, k_s, k_a, k_b


CREASE_FLAT = wp.constant(1.0e-6)  # 1 - n_a . n_b below which two faces are no crease (0.08 deg: a kink of
# f * 1.4e-3 at most, and B ~ s theta^2 / 8 would leave float32's range in the blend's weights)


@wp.func
def barrier(r: wp.vec3, s: float, n: wp.vec3, d: float) -> float:
    """s - d [m] for a point at r (|r| = s) from a point of a face's plane, d = r . n:
    as |r x n|^2 / (s + d), which keeps its digits where s - d would lose them all (a
    shallow crease: B ~ 1e-9 m against float32 steps of 4e-9 m at 5 cm)."""
    c = wp.cross(r, n)
    return wp.dot(c, c) / (s + d)


RING = wp.constant(32)  # triangles at most in a query's neighbourhood (``crease_partner``): the fans of
# the closest triangle's three corners, 13-23 triangles on the bundled scenes' surfaces; a query whose
# fans hold more takes no partner
ring_ints = wp.types.vector(length=32, dtype=wp.int32)
ring_floats = wp.types.vector(length=32, dtype=float)
NO_SADDLE = wp.constant(1.0e30)  # [m]: a triangle the bottleneck search has not reached


@wp.func
def segment_point(x: wp.vec3, xi: wp.vec3, xj: wp.vec3):
    """The closest point of segment (xi, xj) to x: (t from xi, r = x - that point, |r| [m])."""
    e = xj - xi
    te = wp.clamp(wp.dot(x - xi, e) / wp.max(wp.dot(e, e), 1.0e-30), 0.0, 1.0)
    r = x - (xi + te * e)
    return te, r, wp.length(r)


@wp.func
def ring_find(ring: ring_ints, count: int, u: int) -> int:
    found = int(-1)
    for k in range(count):
        if ring[k] == u:
            found = k
    return found


@wp.func
def ring_with_edge(side: TriangleSide, ring: ring_ints, count: int, not_k: int, i: int, j: int) -> int:
    """The neighbourhood's member other than ``not_k`` that has the edge (i, j), -1 if none."""
    found = int(-1)
    for k in range(count):
        if k != not_k:
            tu = side.triangles[ring[k]]
            if has_vertex(tu, i) and has_vertex(tu, j):
                found = k
    return found


@wp.func
def on_feature(tri: wp.vec3i, region: int, c0: int, c1: int, te: float) -> bool:
    """Whether the saddle point (t = te along edge (c0, c1)) lies in the affine hull of the
    minimum's feature (the plane of a face, the line of an edge): then s - d is the barrier
    of ``barrier`` (``d = r . n``) with no offset term."""
    if region == REGION_FACE:
        if has_vertex(tri, c0) and has_vertex(tri, c1):
            return True
        if te == 0.0 and has_vertex(tri, c0):
            return True
        return te == 1.0 and has_vertex(tri, c1)
    k = region - REGION_EDGE
    i = tri[(k + 1) % 3]
    j = tri[(k + 2) % 3]
    if te == 0.0 and (c0 == i or c0 == j):
        return True
    return te == 1.0 and (c1 == i or c1 == j)


@wp.func
def saddle_barrier(x: wp.vec3, c: wp.vec3, r: wp.vec3, s: float, n: wp.vec3, d: float, q: wp.vec3,
                   in_hull: bool) -> float:
    """B = s - d [m] of a minimum (closest point q, normal n, signed distance d) below the
    saddle point c (r = x - c, s = |r|): ``barrier`` where c lies in the feature's hull;
    elsewhere, with c at the height h = (c - q) . n over it (d = r . n + h),
    (|r x n|^2 - h (2 r . n + h)) / (s + d)."""
    if in_hull:
        return barrier(r, s, n, d)
    h = wp.dot(c - q, n)
    cr = wp.cross(r, n)
    return (wp.dot(cr, cr) - h * (2.0 * wp.dot(r, n) + h)) / (s + d)


@wp.func
def is_edge_minimum(x: wp.vec3, side: TriangleSide, positions_t: wp.array(dtype=wp.vec3), u: int, region: int) -> bool:
    """Whether the closest point of triangle u, inside its edge (``region``), is a local
    minimum of the distance over the surface: the triangle across that edge has its
    closest point on the same edge (x is off both faces, over a ridge)."""
    tu = side.triangles[u]
    k = region - REGION_EDGE
    i = tu[(k + 1) % 3]
    j = tu[(k + 2) % 3]
    o = edge_neighbour(side, u, i, j)
    if o < 0:
        return False
    to = side.triangles[o]
    w, r = closest_on_triangle(x, positions_t[to[0]], positions_t[to[1]], positions_t[to[2]])
    if r < REGION_EDGE or r >= REGION_VERTEX:
        return False
    ko = r - REGION_EDGE
    return to[ko] != i and to[ko] != j


@wp.func
def crease_partner(x: wp.vec3, best: int, region_best: int, w_best: wp.vec3, n_best: wp.vec3, d_best: float,
                   side: TriangleSide, positions_t: wp.array(dtype=wp.vec3), law: SurfaceLaw, hits: Hits, t: int):
    """Query t's crease partner (``Hits.alt``, module docstring "Creases"): a second local
    minimum b of the distance over the surface near the closest one a (a face's interior
    or, over a ridge, an edge's), among the triangles of the fans of the closest
    triangle's corners; its saddle, the lowest pass between them, found as a bottleneck
    path over that neighbourhood (crossing the edge between two triangles costs the
    distance to that edge; inside a triangle the distance is convex along a segment, so
    no crossing of one rises above its ends). Both minima outside (d > 0), below the
    saddle (B > 0); of several, the one with the largest weight beta."""
    hits.alt[t] = -1
    if region_best >= REGION_VERTEX or d_best <= 0.0:
        return
    ring = ring_ints(0)
    tri = side.triangles[best]
    ring[0] = best
    count = int(1)
    overflow = int(0)
    for c in range(3):
        v = tri[c]
        for e in range(side.incident_offsets[v], side.incident_offsets[v + 1]):
            u = side.incident[e]
            if ring_find(ring, count, u) < 0:
                if count < RING:
                    ring[count] = u
                    count += 1
                else:
                    overflow = 1
    # a neighbourhood that does not fit takes no partner: the triangles left out can hold the
    # lowest pass, and a higher one found round the rest would not vanish with the partner
    # (its energy would step there); the closest triangle alone has only the kink
    if overflow != 0:
        return
    # the candidates: a face interior, or an edge's interior over a ridge, that is not a's feature
    cand = ring_ints(0)
    regions = ring_ints(0)
    ncand = int(0)
    ai = int(-1)
    aj = int(-1)
    if region_best != REGION_FACE:
        ka = region_best - REGION_EDGE
        ai = tri[(ka + 1) % 3]
        aj = tri[(ka + 2) % 3]
    for k in range(1, count):
        u = ring[k]
        tu = side.triangles[u]
        w, region = closest_on_triangle(x, positions_t[tu[0]], positions_t[tu[1]], positions_t[tu[2]])
        keep = False
        if region == REGION_FACE:
            keep = True
        elif region < REGION_VERTEX:
            kb = region - REGION_EDGE
            bi = tu[(kb + 1) % 3]
            bj = tu[(kb + 2) % 3]
            same = (bi == ai and bj == aj) or (bi == aj and bj == ai)
            if not same:
                keep = is_edge_minimum(x, side, positions_t, u, region)
        if keep:
            cand[ncand] = k
            regions[ncand] = region
            ncand += 1
    if ncand == 0:
        return
    # the bottleneck from a: h[k] the lowest pass height [m] at which triangle k is reached,
    # (s0[k], s1[k]) the edge that sets it, in the orientation of the triangle crossed from
    h = ring_floats(NO_SADDLE)
    s0 = ring_ints(-1)
    s1 = ring_ints(-1)
    h[0] = d_best
    if region_best != REGION_FACE:
        other = ring_with_edge(side, ring, count, 0, ai, aj)
        if other >= 0:
            h[other] = d_best
    for sweep in range(RING):
        changed = int(0)
        for k in range(count):
            if h[k] < NO_SADDLE:
                tk = side.triangles[ring[k]]
                for c in range(3):
                    i = tk[(c + 1) % 3]
                    j = tk[(c + 2) % 3]
                    # into every other member with this edge: more than one where more than two
                    # triangles share it (cells that meet only at an edge); its distance is
                    # computed once, at the first
                    de = float(-1.0)
                    for o in range(count):
                        if o != k:
                            to = side.triangles[ring[o]]
                            if has_vertex(to, i) and has_vertex(to, j):
                                if de < 0.0:
                                    te, r, de = segment_point(x, positions_t[i], positions_t[j])
                                pass_h = wp.max(h[k], de)
                                if pass_h < h[o]:
                                    h[o] = pass_h
                                    if de >= h[k]:
                                        s0[o] = i
                                        s1[o] = j
                                    else:
                                        s0[o] = s0[k]
                                        s1[o] = s1[k]
                                    changed = 1
        if changed == 0:
            break
    q_a = w_best[0] * positions_t[tri[0]] + w_best[1] * positions_t[tri[1]] + w_best[2] * positions_t[tri[2]]
    found_b = float(0.0)
    for m in range(ncand):
        k = cand[m]
        u = ring[k]
        if s0[k] >= 0:
            tu = side.triangles[u]
            w, region, n, d, ok = signed_hit(x, positions_t[tu[0]], positions_t[tu[1]], positions_t[tu[2]], side,
                                             positions_t, u)
            if ok and region == regions[m]:
                c0 = s0[k]
                c1 = s1[k]
                xi = positions_t[c0]
                te, r, s = segment_point(x, xi, positions_t[c1])
                b_a = float(0.0)
                b_b = float(0.0)
                if d > 0.0 and wp.dot(n_best, n) < 1.0 - CREASE_FLAT:
                    cp = xi + te * (positions_t[c1] - xi)
                    q_b = w[0] * positions_t[tu[0]] + w[1] * positions_t[tu[1]] + w[2] * positions_t[tu[2]]
                    b_a = saddle_barrier(x, cp, r, s, n_best, d_best, q_a,
                                         on_feature(tri, region_best, c0, c1, te))
                    b_b = saddle_barrier(x, cp, r, s, n, d, q_b, on_feature(tu, region, c0, c1, te))
                # of several, the one with the largest weight beta (a near tie, not a deep far
                # minimum: measured on cylinder_press, a face 9e-7 m farther with B_b = 2e-7 m took
                # the place of a neighbour 7e-10 m off, whose kink then stalled a load step)
                beta = float(0.0)
                if b_a > 0.0:
                    beta, k_s, k_a, k_b = crease_weights(d_best, d_best + (b_a - b_b), b_a, b_b, law)
                if beta > found_b:
                    found_b = beta
                    hits.alt[t] = u
                    hits.alt_w[t] = w
                    hits.alt_n[t] = n
                    hits.alt_region[t] = region
                    # d_b from d_a and the barriers' difference, not from its own closest point:
                    # float32 puts 2e-9 m of noise in each d at 2 cm, against B_b - B_a ~ 1e-9 m
                    # at a shallow crease, and E_b - E_a weighs grad beta in the force
                    hits.alt_d[t] = d_best + (b_a - b_b)
                    hits.alt_edge[t] = wp.vec2i(c0, c1)
                    hits.alt_t[t] = te
                    hits.alt_m[t] = r / s
                    hits.alt_s[t] = s
                    hits.alt_ba[t] = b_a
                    hits.alt_bb[t] = b_b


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
    law: SurfaceLaw,
    hits: Hits,
    first: int,
    stride: int,
):
    """One query vertex per thread: its closest triangle within ``band`` [m] and the
    signed distance, normal and weights (``Hits``); -1 when none is within the band.
    With ``law.crease_blend`` also its crease partner, if any. Thread i takes query
    first + i * stride (a launch over every query: 0, 1; split over CPU threads,
    each its own residue, so the queries near the other body spread evenly).

    Visits the voxels overlapping the cube of half-width reach[0] around x (clamped
    to the grid, so a query outside the grid still finds triangles inside it) and
    the incident triangles of every triangle-body vertex within reach[0] of x.
    """
    t = wp.tid() * stride + first
    hits.triangle[t] = -1
    hits.alt[t] = -1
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
    write_hit(x, best, side, positions_t, law, hits, t)


@wp.func
def write_hit(x: wp.vec3, best: int, side: TriangleSide, positions_t: wp.array(dtype=wp.vec3), law: SurfaceLaw,
              hits: Hits, t: int):
    """Query t's hit with its closest triangle ``best`` (-1: none) and, with
    ``law.crease_blend``, its crease partner."""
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
    if law.crease_blend != 0:
        crease_partner(x, best, region, w, n, d, side, positions_t, law, hits, t)


@wp.kernel
def probe_query(side: TriangleSide, positions_t: wp.array(dtype=wp.vec3), points: wp.array(dtype=wp.vec3),
                band: float, law: SurfaceLaw, hits: Hits):
    """``surface_query`` without the grid, for the tests: point t against every triangle
    (the closest within ``band`` [m], ties to the lower index), then ``write_hit``."""
    t = wp.tid()
    hits.triangle[t] = -1
    hits.alt[t] = -1
    x = points[t]
    best = int(-1)
    best_d2 = float(band * band)
    for k in range(side.triangles.shape[0]):
        tri = side.triangles[k]
        d2 = triangle_distance_sq(x, positions_t[tri[0]], positions_t[tri[1]], positions_t[tri[2]])
        if d2 <= band * band and (best < 0 or closer(d2, k, best_d2, best)):
            best = k
            best_d2 = d2
    write_hit(x, best, side, positions_t, law, hits, t)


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


@wp.func
def crease_energy(hits: Hits, law: SurfaceLaw, t: int) -> float:
    """(1 - beta) E(delta - d_a) + beta E(delta - d_b) [J] of a query with a partner."""
    beta, k_s, k_a, k_b = crease_weights(hits.d[t], hits.alt_d[t], hits.alt_ba[t], hits.alt_bb[t], law)
    return ((1.0 - beta) * gap_energy(law.thickness - hits.d[t], law)
            + beta * gap_energy(law.thickness - hits.alt_d[t], law))


@wp.func
def crease_force(hits: Hits, side: TriangleSide, v_q: wp.vec3, velocities_t: wp.array(dtype=wp.vec3),
                 law: SurfaceLaw, t: int):
    """-grad E of a query with a crease partner, as three balanced parts (module
    docstring): F_a [N] on the query vertex with -w_a,k F_a on the closest minimum's
    triangle corners (its barycentric weights: an edge minimum's fall on that edge's two
    ends), F_b likewise on the partner's, and F_e on the query vertex with -(1 - t) F_e,
    -t F_e on the two ends of the saddle's edge (``Hits.alt_edge``). Damping and
    friction act per face, weighted as its energy."""
    d_a = hits.d[t]
    d_b = hits.alt_d[t]
    beta, k_s, k_a, k_b = crease_weights(d_a, d_b, hits.alt_ba[t], hits.alt_bb[t], law)
    g_a = law.thickness - d_a
    g_b = law.thickness - d_b
    n_a = hits.n[t]
    n_b = hits.alt_n[t]
    f_a = contact_force(g_a, n_a, v_q - corner_velocity(velocities_t, side.triangles[hits.triangle[t]], hits.w[t]), law)
    f_b = contact_force(g_b, n_b, v_q - corner_velocity(velocities_t, side.triangles[hits.alt[t]], hits.alt_w[t]), law)
    de = gap_energy(g_b, law) - gap_energy(g_a, law)
    big_a = (1.0 - beta) * f_a - de * k_a * n_a
    big_b = beta * f_b - de * k_b * n_b
    big_e = -de * k_s * hits.alt_m[t]
    return big_a, big_b, big_e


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
    if hits.triangle[t] >= 0 and hits.alt[t] >= 0:
        iq = vertices_q[t]
        big_a, big_b, big_e = crease_force(hits, side, velocities_q[iq], velocities_t, law, t)
        f = big_a + big_b + big_e
        wp.atomic_add(forces_q, iq, f)
        wp.atomic_add(record_q, iq, f)
        ta = side.triangles[hits.triangle[t]]
        tb = side.triangles[hits.alt[t]]
        wa = hits.w[t]
        wb = hits.alt_w[t]
        for k in range(3):
            wp.atomic_sub(forces_t, ta[k], wa[k] * big_a)
            wp.atomic_sub(record_t, ta[k], wa[k] * big_a)
            wp.atomic_sub(forces_t, tb[k], wb[k] * big_b)
            wp.atomic_sub(record_t, tb[k], wb[k] * big_b)
        edge = hits.alt_edge[t]
        te = hits.alt_t[t]
        wp.atomic_sub(forces_t, edge[0], (1.0 - te) * big_e)
        wp.atomic_sub(record_t, edge[0], (1.0 - te) * big_e)
        wp.atomic_sub(forces_t, edge[1], te * big_e)
        wp.atomic_sub(record_t, edge[1], te * big_e)
        return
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
    """Per query vertex: E(delta - d) [J] (0 without a hit), blended at a crease."""
    t = wp.tid()
    if hits.triangle[t] >= 0 and hits.alt[t] >= 0:
        out[t] = crease_energy(hits, law, t)
        return
    out[t] = gap_energy(hit_gap(hits, law, t), law)


@wp.func
def face_rule(iq: int, tri: wp.vec3i, w: wp.vec3, n: wp.vec3, velocities_q: wp.array(dtype=wp.vec3),
              velocities_t: wp.array(dtype=wp.vec3), law: SurfaceLaw, g: float) -> ContactRule:
    """``fixed_normal_rule`` of query vertex iq against triangle ``tri`` (weights w,
    normal n, gap g > 0 [m])."""
    v_rel = velocities_q[iq] - corner_velocity(velocities_t, tri, w)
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


@wp.func
def fixed_normal_rule(hits: Hits, side: TriangleSide, vertices_q: wp.array(dtype=wp.int32),
                      velocities_q: wp.array(dtype=wp.vec3), velocities_t: wp.array(dtype=wp.vec3), law: SurfaceLaw,
                      t: int, g: float) -> ContactRule:
    """Query t's contact (gap g > 0 [m]) as a slot rule in body numbering: vertices,
    weights, normal, kn = f'(g) = k min(g/delta, 1), damping c min(g/delta, 1) on
    approach, friction's transverse damping."""
    return face_rule(vertices_q[t], side.triangles[hits.triangle[t]], hits.w[t], hits.n[t], velocities_q,
                     velocities_t, law, g)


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
    base_alt: int,
    ck: float,
    cc: float,
    jac: ContactJac,
    pdiag: wp.array(dtype=wp.mat33),
):
    """The Jacobian of ``surface_forces`` with n and w held fixed over the step:
    d = n . (x_q - sum w_k x_k) + const, so -df/dx = f'(g) J^T n n^T J with
    f'(g) = k min(g/delta, 1); damping c min(g/delta, 1) n n^T on approach; friction
    as the penalty rules (transverse damping mu f_n / sqrt(|v_t|^2 + v_s^2)). Slot
    ``base_alt + t``, a crease partner's, stays inactive: the blend acts in load steps,
    which take ``surface_hessian.surface_hessians``; a partner met here gets the closest
    face's Jacobian alone, as fixed-normal an approximation as the rest."""
    t = wp.tid()
    slot = base + t
    jac.idx[slot] = wp.vec4i(-1, -1, -1, -1)
    jac.idx[base_alt + t] = wp.vec4i(-1, -1, -1, -1)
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
