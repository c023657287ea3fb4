"""The surface rule's crease blend (``voxcol.kernels.surface``, "Creases"): a vertex over
a concave edge, in the face regions of both triangles that share it, takes a blend of
the two contacts whose energy is smooth across the bisector, where the closest
triangle alone has a kink (its force jumps by f |n_a - n_b|)."""

import numpy as np
import pytest
import warp as wp

from voxcol import Body, Material
from voxcol.collision import Collision

H = 0.01
THICKNESS = 0.1 * H
SLOPE = 0.2  # the groove's flanks rise 0.2 m/m: normals 2 x 11.3 deg apart
hex_grid = None
corner_down_rotation = None


@pytest.fixture(autouse=True)
def _hex(hex_mesh, corner_down):
    global hex_grid, corner_down_rotation
    hex_grid, corner_down_rotation = hex_mesh, corner_down


def _groove(device, offset, height=0.5 * THICKNESS, blend=True, slope=SLOPE):
    """A: a 4 x 4 x 2 block whose top rises by SLOPE |x - 20 mm|, a V groove whose
    concave creases run along x = 20 mm; B: one cube (0.7 H) standing on a corner,
    that corner ``height`` [m] above the groove's bottom line and ``offset`` [m] across
    it (its other corners are over 3 mm higher, outside the band)."""
    v, c = hex_grid((4, 4, 2), H)
    top = v[:, 2] > 2 * H - 1e-9
    v[top, 2] += slope * np.abs(v[top, 0] - 2 * H)
    a = Body.from_hex_mesh(v, c, Material(youngs_modulus=3e3), spacing=H, device=device, name="groove")
    vb, cb = hex_grid((1, 1, 1), 0.7 * H)
    vb = vb @ corner_down_rotation.T
    lowest = vb[np.argmin(vb[:, 2])]
    vb = vb - lowest + np.array([2 * H + offset, 1.5 * H, 2 * H + height])
    b = Body.from_hex_mesh(vb, cb, Material(youngs_modulus=3e3), spacing=0.7 * H, device=device, name="corner")
    col = Collision(a, b, H, stiffness=200.0, eliminator="surface", thickness=THICKNESS)
    col.eliminator.law.crease_blend = 1 if blend else 0
    corner = int(np.argmin(b.positions_np()[:, 2]))
    return a, b, col, corner


def _partners(col) -> int:
    return int((col.eliminator._pair.to_b.hits.alt.numpy() >= 0).sum())


def _corner_force(device, offsets, blend):
    out = []
    a, b, col, corner = _groove(device, 0.0, blend=blend)
    x0 = b.positions_np().copy()
    for s in offsets:
        b.positions.assign((x0 + np.array([s, 0.0, 0.0])).astype(np.float32))
        col.apply()
        out.append(col.contact_force_b.numpy()[corner].astype(np.float64))
    return np.array(out)


def _gap_energy(g, k, delta):
    e = g - delta
    return 0.0 if g <= 0 else (k * g ** 3 / (6 * delta) if g <= delta else
                               k * delta ** 2 / 6 + k * delta * e / 2 + k * e ** 2 / 2)


def _blend_energy(y, k, delta):
    """The blended energy (float64) of the query vertex y[0] against the faces (y[1], y[2],
    y[3]) and (y[2], y[1], y[4]) sharing the edge (y[1], y[2]), both outward."""
    x, i, j, oa, ob = y

    def plane(p0, p1, p2):
        n = np.cross(p1 - p0, p2 - p0)
        return float((x - p0) @ n / np.linalg.norm(n))

    def outside(d):  # 0 inside, 1 from delta/4 out, a smoothstep between
        u = np.clip(d / (0.25 * delta), 0.0, 1.0)
        return u * u * (3 - 2 * u)

    d_a, d_b = plane(i, j, oa), plane(j, i, ob)
    e = j - i
    t = np.clip((x - i) @ e / (e @ e), 0.0, 1.0)
    s = np.linalg.norm(x - (i + t * e))
    b_a, b_b = s - d_a, outside(d_a) * outside(d_b) * (s - d_b)
    beta = b_b ** 2 / (b_a ** 2 + b_b ** 2)
    return (1 - beta) * _gap_energy(delta - d_a, k, delta) + beta * _gap_energy(delta - d_b, k, delta)


@pytest.mark.parametrize("offset,height,slope", [(0.0, 0.5, SLOPE), (2.0e-5, 0.5, SLOPE), (-4.0e-5, 0.5, SLOPE),
                                                 (8.0e-5, 0.5, SLOPE), (0.0, 0.15, SLOPE), (1.0e-5, 0.15, SLOPE),
                                                 (0.0, 0.5, 0.01), (5.0e-7, 0.5, 0.01)])
def test_the_blended_force_is_minus_the_gradient_of_the_blended_energy(device, offset, height, slope):
    """The kernels' forces on the query vertex and on the four corners of the two faces
    against central differences (float64) of the blended energy written out here from
    the docstring's formula, and the kernels' energy against it: on the bisector
    (beta = 1/2) and off it, closer than delta/4 (the outside ramp acting), and over a
    shallow crease (slope 0.01: normals 1.15 deg apart, the blend 2.5 um wide, B ~ 3e-8 m
    against float32 steps of 2e-9 m at 20 mm)."""
    a, b, col, corner = _groove(device, offset, height=height * THICKNESS, slope=slope)
    col.apply()
    hits = col.eliminator._pair.to_b.hits
    alt = hits.alt.numpy()
    assert (alt >= 0).sum() == 1
    assert (col.eliminator._pair.to_a.hits.triangle.numpy() < 0).all()  # only B's corner touches
    q = int(np.flatnonzero(alt >= 0)[0])
    tris = a.surface_triangles_np
    ta, tb = tris[hits.triangle.numpy()[q]], tris[alt[q]]
    i, j = hits.alt_edge.numpy()[q]
    # the shared edge as (i, j) in ta's counter-clockwise order, so tb runs j -> i
    ka = list(ta).index(i)
    if ta[(ka + 1) % 3] != j:
        i, j = j, i
    oa = int(next(v for v in ta if v not in (i, j)))
    ob = int(next(v for v in tb if v not in (i, j)))
    xa, xb = a.positions_np().astype(np.float64), b.positions_np().astype(np.float64)
    corner = int(b.surface_vertices_np[q])
    y0 = np.array([xb[corner], xa[i], xa[j], xa[oa], xa[ob]])
    k, delta = float(col.eliminator.law.stiffness), float(col.eliminator.law.thickness)
    grad = np.zeros_like(y0)
    eps = 1.0e-8  # [m]: float64, against a blend ~0.1 mm wide
    for m in range(5):
        for c in range(3):
            yp, ym = y0.copy(), y0.copy()
            yp[m, c] += eps
            ym[m, c] -= eps
            grad[m, c] = (_blend_energy(yp, k, delta) - _blend_energy(ym, k, delta)) / (2 * eps)
    fa, fb = col.contact_force_a.numpy().astype(np.float64), col.contact_force_b.numpy().astype(np.float64)
    kernel = np.array([fb[corner], fa[i], fa[j], fa[oa], fa[ob]])
    scale = np.abs(grad).max()
    kink = np.linalg.norm(fb[corner]) * 2 * np.sin(np.arctan(slope))  # f |n_a - n_b|
    print(f"offset {offset:+.0e} height {height} slope {slope}: largest |dE/dy| {scale:.4e} N, kink {kink:.3e} N, "
          f"kernel - (-grad) {np.abs(kernel + grad).max():.3e} N")
    assert np.isfinite(kernel).all()
    # float32 geometry at 20 mm from the origin (ulp 2e-9 m against B ~ 1e-5 m at the
    # groove's bisector): measured 1e-5 of the largest component at worst (height 0.15);
    # at the shallow crease the error against the kink the blend smooths matters:
    # measured 2.8e-4 of it (1.4e-7 N against 5e-4 N, offset 5e-7 m; 4x the kink before d_b was
    # derived from the barriers, and NaN on the bisector before the weights avoided den^2).
    np.testing.assert_allclose(kernel, -grad, atol=5e-4 * scale)
    assert np.abs(kernel + grad).max() <= 0.01 * kink
    assert col.energy() == pytest.approx(_blend_energy(y0, k, delta), rel=1e-4)


def test_the_force_is_continuous_across_the_groove_and_jumps_without_the_blend(device):
    """The corner swept across the groove in 1 um steps: with the blend the force
    changes by little from step to step; the closest triangle alone (the positive
    control) jumps on the bisector by about f |n_a - n_b| = 0.39 f."""
    offsets = np.linspace(-2.0e-4, 2.0e-4, 401)
    smooth = _corner_force(device, offsets, blend=True)
    kinked = _corner_force(device, offsets, blend=False)
    f = np.linalg.norm(kinked, axis=1).max()
    jump_smooth = np.linalg.norm(np.diff(smooth, axis=0), axis=1).max()
    jump_kinked = np.linalg.norm(np.diff(kinked, axis=0), axis=1).max()
    print(f"f {f:.4e} N, largest step-to-step change: blend {jump_smooth:.3e} N, closest alone {jump_kinked:.3e} N")
    assert jump_kinked > 0.3 * f
    assert jump_smooth < 0.02 * f
    # Away from the bisector (beyond the blend) both rules agree bit for bit.
    far = np.abs(offsets) > 1.5e-4
    assert np.array_equal(smooth[far], kinked[far])


def test_forces_and_torques_balance_with_a_partner(device):
    a, b, col, _ = _groove(device, 2.0e-5)
    col.apply()
    assert _partners(col) == 1
    fa, fb = col.contact_force_a.numpy().astype(np.float64), col.contact_force_b.numpy().astype(np.float64)
    xa, xb = a.positions_np().astype(np.float64), b.positions_np().astype(np.float64)
    scale = np.abs(fb).sum()
    assert scale > 0.0
    assert np.abs(fa.sum(axis=0) + fb.sum(axis=0)).max() <= 1e-5 * scale
    assert np.abs(np.cross(xa, fa).sum(axis=0) + np.cross(xb, fb).sum(axis=0)).max() <= 1e-5 * scale * H


def test_no_partner_on_a_flat_surface(device):
    """A flat top has no concave crease: the blend finds no partner and the forces are
    those of the closest triangle, bit for bit."""
    forces = []
    for blend in (True, False):
        a, b, col, _ = _groove(device, 3.0e-3, blend=blend)
        v = a.positions_np().copy()
        top = v[:, 2] > 2 * H - 1e-9
        v[top, 2] = 2 * H
        a.positions.assign(v)
        col.apply()
        assert _partners(col) == 0
        forces.append(col.contact_force_b.numpy().copy())
        assert np.abs(forces[-1]).sum() > 0.0
    assert np.array_equal(forces[0], forces[1])


def test_the_newton_matrix_holds_the_crease_against_a_sideways_move(device):
    """At the bisector the blend's cross term is the crease's stiffness against a
    sideways move, (f / B) u u^T (u = grad d_a - grad d_b), and the load step's
    Newton matrix carries its positive part: the corner's sideways row of the
    product follows central differences of the force."""
    from voxcol.implicit import ImplicitSimulator

    a, b, col, corner = _groove(device, 0.0)
    bare = ImplicitSimulator([a, b], dt=1e-3)
    sim = ImplicitSimulator([a, b], [col], dt=1e-3)
    sim.operator.exact_contact_hessian = True
    sim.global_forces()
    assert _partners(col) == 1
    p = np.zeros((a.num_vertices + b.num_vertices, 3))
    row = a.num_vertices + corner
    p[row, 0] = 1.0  # across the groove
    eps = 2e-6  # [m]: against ~50 um over which the blend changes, 1000 float32 steps
    x0 = np.concatenate([a.positions_np(), b.positions_np()]).astype(np.float64)
    forces = []
    for s in (eps, -eps):
        a.positions.assign((x0 + s * p)[:a.num_vertices].astype(np.float32))
        b.positions.assign((x0 + s * p)[a.num_vertices:].astype(np.float32))
        forces.append(sim.global_forces() - bare.global_forces())  # the contacts' part: springs cancel
    a.positions.assign(x0[:a.num_vertices].astype(np.float32))
    b.positions.assign(x0[a.num_vertices:].astype(np.float32))
    fd = (forces[0] - forces[1]) / (2 * eps)
    jp = sim.jacobian_products(p)[0] - bare.jacobian_products(p)[0]
    print(f"sideways stiffness: product {jp[row, 0]:.4e} N/m, central differences {fd[row, 0]:.4e} N/m")
    # Measured -416.5 against -413.1 N/m, 0.8 % apart (the opposite corners' lumping;
    # the dropped (E_a - E_b) grad^2 beta is 0 on the bisector); the two faces'
    # weighted Hessians alone give -4.87 N/m, 1.2 % of it (measured with the cross
    # term switched off in the kernel): the tolerance is far inside that.
    assert jp[row, 0] == pytest.approx(fd[row, 0], rel=0.05)  # both -K p


def test_a_crease_flatter_than_the_floor_takes_no_partner(device):
    """Faces whose normals are within 1 - n_a . n_b < 1e-6 of each other (slope 5e-4:
    2e-7) are no crease: no partner, and a finite force on the bisector (the kink there
    is below f * 1.4e-3)."""
    a, b, col, corner = _groove(device, 0.0, slope=5.0e-4)
    col.apply()
    assert _partners(col) == 0
    f = col.contact_force_b.numpy()[corner]
    assert np.isfinite(f).all() and np.linalg.norm(f) > 0.0


# -- ties the shared-edge pair does not cover: two edges over ridges, two faces sharing only a vertex --
# A closed fan of six triangles around p (index 0), ring vertices 1..6 counter-clockwise
# seen from the query side, built straight into the kernels' triangle side.
FAN = np.array([[0, 1 + k, 1 + (k + 1) % 6] for k in range(6)], dtype=np.int32)
RIDGE_SLOPE = 0.2
RIDGE_THICKNESS = 1.0e-3  # delta [m] for the ridges
RIDGE_HEIGHT = 5.0e-4  # the query's height over p [m]: 0.5 delta
# Two ridges (along +x and +y from p) with a valley (the diagonal to ring vertex 2) between:
# a vertex over the quadrant within S h of both is closest to the two ridge edges (the
# implant's expander vertex 80 at frame 26: tissue creases 45 deg apart meeting at a vertex).
RIDGES = np.array([[0, 0, 0], [H, 0, 0], [H, H, -RIDGE_SLOPE * H], [0, H, 0], [-H, 0, 0],
                   [-H, -H, -RIDGE_SLOPE * H], [0, -H, 0]], dtype=np.float64)
# The tissue's fan at its vertex 12536 in cylinder_press's quasi-static load step 29 (from
# the saved end-state, relative to that vertex [m]), where indenter vertex 254 stalled at
# 7.3e-4 N: two faces sharing only p (fan triangles 0 and 4) hold minima 3e-11 m apart,
# the saddle on the edge to ring vertex 6, between triangle 4 and triangle 5.
PRESS_FAN = np.array([[0, 0, 0], [-2.552068359e-03, -2.485440578e-03, -6.067706272e-05],
                      [-8.461377547e-06, -2.462807810e-03, -3.396812826e-05],
                      [2.529632966e-03, 4.044547677e-05, -3.381632268e-05],
                      [2.452398385e-03, 2.354186494e-03, 6.856243126e-04],
                      [-1.321983405e-05, 2.354210708e-03, 5.795098841e-04],
                      [-2.522304687e-03, -2.572685480e-05, 4.762969911e-05]])
PRESS_QUERY = np.array([-1.448990838e-05, -2.614222467e-05, 1.872312278e-04])
PRESS_THICKNESS, PRESS_STIFFNESS = 2.0e-4, 1.0e4  # cylinder_press's surface law


def _fan_side(device, verts, triangles=FAN):
    from voxcol.collision.surface import incident_triangles
    from voxcol.kernels import surface as sk

    offsets, incident = incident_triangles(triangles, len(verts))
    side = sk.TriangleSide()
    side.triangles = wp.array(triangles, dtype=wp.vec3i, device=device)
    side.incident_offsets = wp.array(offsets, dtype=wp.int32, device=device)
    side.incident = wp.array(incident, dtype=wp.int32, device=device)
    return side, wp.array(np.asarray(verts, np.float32), dtype=wp.vec3, device=device)


def _fan_contact(device, verts, points, thickness, stiffness, blend=True, triangles=FAN):
    """The probe query (every triangle tried, then the partner search) and the force and
    energy kernels on each point (one point per launch: its forces on the fan's vertices)."""
    from voxcol.collision.surface import new_hits
    from voxcol.kernels import surface as sk

    side, xt = _fan_side(device, verts, triangles)
    law = sk.SurfaceLaw()
    law.stiffness, law.damping, law.friction, law.slip_speed = stiffness, 0.0, 0.0, 1.0e-3
    law.thickness, law.crease_blend = thickness, 1 if blend else 0
    out = []
    for x in np.atleast_2d(points):
        hits = new_hits(1, device)
        pts = wp.array(np.asarray([x], np.float32), dtype=wp.vec3, device=device)
        wp.launch(sk.probe_query, dim=1, inputs=[side, xt, pts, 2.0 * thickness, law, hits], device=device)
        fq, ft = wp.zeros(1, dtype=wp.vec3, device=device), wp.zeros(len(verts), dtype=wp.vec3, device=device)
        rq, rt = wp.zeros_like(fq), wp.zeros_like(ft)
        zq, zt = wp.zeros(1, dtype=wp.vec3, device=device), wp.zeros(len(verts), dtype=wp.vec3, device=device)
        wp.launch(sk.surface_forces, dim=1, device=device,
                  inputs=[hits, side, wp.array([0], dtype=wp.int32, device=device), pts, zq, zt, law, fq, ft, rq, rt])
        e = wp.zeros(1, dtype=float, device=device)
        wp.launch(sk.surface_energies, dim=1, inputs=[hits, law, e], device=device)
        out.append(dict(fq=fq.numpy()[0].astype(np.float64), ft=ft.numpy().astype(np.float64), energy=float(e.numpy()[0]),
                        alt=int(hits.alt.numpy()[0]), tri=int(hits.triangle.numpy()[0]),
                        region=int(hits.region.numpy()[0]), alt_region=int(hits.alt_region.numpy()[0])))
    return out


def _segment_distance(x, a, b):
    e = b - a
    t = np.clip((x - a) @ e / (e @ e), 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t * e)))


def _fan_blend_energy(y, minima, k, delta):
    """The blended energy (float64) of the query y[0] over the fan y[1:] between two of its
    minima, each ("face", k) (fan triangle k: the distance to its plane) or ("edge", m) (the
    edge from p to ring vertex m: the distance to that segment); the saddle s is the lowest
    pass between them around p: of the two ways round, the one whose highest crossed edge
    (p to each ring vertex strictly between them) is the lowest."""
    x, p, ring = y[0], y[1], y[2:]

    def distance(kind, m):
        if kind == "edge":
            return _segment_distance(x, p, ring[m])
        a, b = ring[m], ring[(m + 1) % 6]
        n = np.cross(a - p, b - p)
        return float((x - p) @ n / np.linalg.norm(n))

    def ccw(f0, f1):  # the edges crossed going counter-clockwise from feature f0 to f1
        (k0, m0), (k1, m1) = f0, f1
        start = m0 + 1  # past face m0 (between edges m0 and m0 + 1) or edge m0
        stop = m1 if k1 == "face" else m1 - 1  # into face m1, or across face m1 - 1 onto edge m1
        while stop < start - 1:
            stop += 6
        return [e % 6 for e in range(start, stop + 1)]

    d = [distance(*f) for f in minima]
    ways = [ccw(minima[0], minima[1]), ccw(minima[1], minima[0])]
    s = min(max(_segment_distance(x, p, ring[e]) for e in way) for way in ways if way)

    def outside(dd):  # 0 inside, 1 from delta/4 to delta, 0 again from 2 delta
        u = np.clip(dd / (0.25 * delta), 0.0, 1.0)
        v = np.clip(2.0 - dd / delta, 0.0, 1.0)
        return u * u * (3 - 2 * u) * v * v * (3 - 2 * v)

    b_a, b_b = s - d[0], outside(d[0]) * outside(d[1]) * (s - d[1])
    beta = b_b ** 2 / (b_a ** 2 + b_b ** 2)
    return (1 - beta) * _gap_energy(delta - d[0], k, delta) + beta * _gap_energy(delta - d[1], k, delta)


def _central_gradient(energy, y0, eps=1.0e-9):
    """Central differences (float64) of energy(y) at y0 over every coordinate; eps [m]
    against a blend ~4-30 um wide."""
    grad = np.zeros_like(y0)
    for m in range(len(y0)):
        for c in range(3):
            yp, ym = y0.copy(), y0.copy()
            yp[m, c] += eps
            ym[m, c] -= eps
            grad[m, c] = (energy(yp) - energy(ym)) / (2 * eps)
    return grad


def _ridge_query(a, offset):
    """Over the quadrant between the ridges, ``a`` [m] out along the valley and ``offset``
    [m] across it: the two ridges' distances tie at offset 0."""
    return np.array([a + offset, a - offset, RIDGE_HEIGHT])


PRESS_ACROSS = np.array([0.0, 1.0, 0.0])  # across the tie: d_a - d_b changes by 0.23 of a move along it


def _tie_case(case, offset):
    """(fan vertices, query, thickness, stiffness, its two minima) of a named tie."""
    if case == "press corner":
        return PRESS_FAN, PRESS_QUERY + offset * PRESS_ACROSS, PRESS_THICKNESS, PRESS_STIFFNESS, \
            [("face", 4), ("face", 0)]
    a = {"ridges, saddle at p": 4.0e-5, "ridges, saddle on the valley": 7.0e-5}[case]
    return RIDGES, _ridge_query(a, offset), RIDGE_THICKNESS, 200.0, [("edge", 0), ("edge", 2)]


TIES = ["ridges, saddle at p", "ridges, saddle on the valley", "press corner"]


@pytest.mark.parametrize("case", TIES)
@pytest.mark.parametrize("offset", [0.0, 1.0e-6, -3.0e-6, -8.0e-6])
def test_a_tie_of_two_edges_or_across_a_corner_is_blended_with_the_exact_force(device, case, offset):
    """Over two ridges meeting at a vertex (each minimum on an edge; the saddle at the
    vertex for a query within S h / 2 of both, on the valley between beyond that) and over
    the press's corner (two faces that share only a vertex, the saddle on an edge of a third
    face's): the query finds the other minimum as its partner, and the kernels' forces on the
    query and on the fan's seven vertices are minus the central differences (float64) of
    the blended energy written out here, its saddle the lowest pass around the vertex.
    (At the press's corner 6 um the other way, fan triangle 5's closest point enters its face:
    a third minimum, which takes the partner's place; the blend pairs two minima only.)"""
    verts, x, delta, k, minima = _tie_case(case, offset)
    got = _fan_contact(device, verts, x, delta, k)[0]
    assert got["alt"] >= 0
    assert (got["region"] > 0) == (minima[0][0] == "edge") and (got["alt_region"] > 0) == (minima[0][0] == "edge")
    assert {got["tri"], got["alt"]} <= set(range(6))
    y0 = np.vstack([x[None], np.asarray(verts, np.float32).astype(np.float64)])
    y0[0] = np.asarray(x, np.float32)  # the kernels see float32 positions
    grad = _central_gradient(lambda y: _fan_blend_energy(y, minima, k, delta), y0)
    kernel = np.vstack([got["fq"][None], got["ft"]])
    scale = np.abs(grad).max()
    f = np.linalg.norm(got["fq"])
    print(f"{case} offset {offset:+.0e}: regions {got['region']}/{got['alt_region']}, largest |dE/dy| {scale:.4e} N, "
          f"kernel - (-grad) {np.abs(kernel + grad).max():.3e} N")
    assert np.isfinite(kernel).all() and scale > 0.0
    # Measured at most 4.2e-6 of the largest component (the press's corner, float32 positions
    # 2.5 mm from p against B ~ 1e-6 m; the ridges 5e-7): a wrong saddle, a missing grad s or
    # grad d_b term, or a partner's weights on the wrong corners are 1e-2 and more.
    np.testing.assert_allclose(kernel, -grad, atol=5e-5 * scale)
    assert got["energy"] == pytest.approx(_fan_blend_energy(y0, minima, k, delta), rel=1e-4)
    # forces and torques balance (about the origin, p)
    xs = y0
    assert np.abs(kernel.sum(axis=0)).max() <= 1e-5 * np.abs(kernel).sum()
    assert np.abs(np.cross(xs, kernel).sum(axis=0)).max() <= 1e-5 * np.abs(kernel).sum() * np.abs(xs).max()


@pytest.mark.parametrize("case,half_width,steps", [("ridges, saddle at p", 4.0e-5, 321),
                                                   ("press corner", 2.0e-5, 401)])
def test_the_force_is_continuous_across_these_ties_and_jumps_without_the_blend(device, case, half_width, steps):
    """The query swept across the tie: with the blend the force changes little from step
    to step; the closest triangle alone (the positive control) jumps on the tie (measured:
    0.112 f over the ridges, 0.119 f at the press's corner, in 0.25 and 0.1 um steps) while
    the blend's largest step is 0.25 % and 0.70 % of f (the latter where a third minimum
    takes the partner's place, 6 um off the tie)."""
    offsets = np.linspace(-half_width, half_width, steps)
    forces = {}
    for blend in (True, False):
        forces[blend] = np.array([_fan_contact(device, *_tie_case(case, o)[:4], blend=blend)[0]["fq"]
                                  for o in offsets])
    f = np.linalg.norm(forces[False], axis=1).max()
    jump = {b: np.linalg.norm(np.diff(v, axis=0), axis=1).max() for b, v in forces.items()}
    print(f"{case}: f {f:.4e} N, largest step-to-step change: blend {jump[True]:.3e} N, closest alone {jump[False]:.3e} N")
    assert jump[False] > 0.08 * f
    assert jump[True] < 0.02 * f


def test_a_flat_fan_takes_no_partner_and_the_same_forces(device):
    """The ridges' fan flattened: no minimum but the closest, no partner, and the forces
    of the closest triangle alone, bit for bit."""
    flat = RIDGES.copy()
    flat[:, 2] = 0.0
    x = _ridge_query(4.0e-5, 1.0e-5)
    on, off = (_fan_contact(device, flat, x, RIDGE_THICKNESS, 200.0, blend=b)[0] for b in (True, False))
    assert on["alt"] < 0 and np.abs(on["fq"]).sum() > 0.0
    assert np.array_equal(on["fq"], off["fq"]) and np.array_equal(on["ft"], off["ft"])


def test_the_valley_term_holds_the_ridges_tie_against_a_sideways_move(device):
    """On the ridges' tie the query's block of the valley term (``crease_valley_general``:
    lambda e_x e_x^T) is the stiffness across the tie: against central differences of the
    query's force along u = (1, -1, 0) / sqrt(2) (there E_a = E_b, so the dropped
    (E_a - E_b) grad^2 beta is 0) with the two edges' own Hessians, weighted: measured
    198.4 - 24.3 = 174.1 N/m against 173.9 N/m (the edges' part, negative across them, is
    what the PSD projection takes out of the Newton matrix, 14 % stiffer than the energy)."""
    from voxcol.collision.surface import new_hits
    from voxcol.kernels import surface as sk
    from voxcol.kernels import surface_hessian as sh

    a = 4.0e-5
    u = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
    eps = 2.0e-7  # [m]: against the ~10 um over which the blend turns

    def force(s):
        return _fan_contact(device, RIDGES, _ridge_query(a, 0.0) + s * u, RIDGE_THICKNESS, 200.0)[0]["fq"]

    fd = -(force(eps) - force(-eps)) @ u / (2 * eps)  # u^T K u, K = -df/dx
    side, xt = _fan_side(device, RIDGES)
    law = sk.SurfaceLaw()
    law.stiffness, law.damping, law.friction, law.slip_speed = 200.0, 0.0, 0.0, 1.0e-3
    law.thickness, law.crease_blend = RIDGE_THICKNESS, 1
    hits = new_hits(1, device)
    pts = wp.array(np.asarray([_ridge_query(a, 0.0)], np.float32), dtype=wp.vec3, device=device)
    wp.launch(sk.probe_query, dim=1, inputs=[side, xt, pts, 2.0 * RIDGE_THICKNESS, law, hits], device=device)
    lam, e_x = wp.zeros(1, dtype=float, device=device), wp.zeros(1, dtype=wp.vec3, device=device)
    wp.launch(sh.probe_valley, dim=1, inputs=[hits, side, law, lam, e_x], device=device)
    valley = float(lam.numpy()[0]) * float(e_x.numpy()[0].astype(np.float64) @ u) ** 2
    # each edge's own u^T Hess E u, weighted 1/2 (float64): E'' (n.u)^2 - f (1 - (e.u)^2 - (n.u)^2) / d
    x = _ridge_query(a, 0.0)
    edges = 0.0
    for end in (RIDGES[1], RIDGES[3]):
        e = end / np.linalg.norm(end)
        q = (x @ e) * e
        d = np.linalg.norm(x - q)
        n = (x - q) / d
        g = RIDGE_THICKNESS - d
        f = 200.0 * g * g / (2 * RIDGE_THICKNESS)
        edges += 0.5 * (200.0 * g / RIDGE_THICKNESS * (n @ u) ** 2 - f * (1 - (e @ u) ** 2 - (n @ u) ** 2) / d)
    print(f"sideways stiffness: valley term {valley:.4e} N/m, the edges' own {edges:.4e} N/m, "
          f"central differences {fd:.4e} N/m")
    assert fd > 0.0
    assert valley + edges == pytest.approx(fd, rel=0.02)


def _split_ridges(m):
    """The ridges' fan with each of its six triangles split into m coplanar ones along its
    outer edge (the same surface, 6 m triangles at p), numbered from the fan's third
    triangle on, so that the quadrant between the ridges (where the lowest pass lies) comes
    last in p's list: (vertices, triangles, each vertex's index in RIDGES or -1)."""
    p, ring = RIDGES[0], RIDGES[1:]
    points, original = [], []
    for step in range(6):
        k = (2 + step) % 6
        for i in range(m):
            points.append(ring[k] + (i / m) * (ring[(k + 1) % 6] - ring[k]))
            original.append(1 + k if i == 0 else -1)
    n = 6 * m
    triangles = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)], dtype=np.int32)
    return np.vstack([p[None], points]), triangles, np.array([0] + original)


def _closest_energy(y, k, delta):
    """E(delta - d) (float64) of the query y[0] over the ridges' fan y[1:] without the
    blend: d the distance to the nearer of its two ridge edges (p to ring vertices 0, 2)."""
    x, p, ring = y[0], y[1], y[2:]
    d = min(_segment_distance(x, p, ring[0]), _segment_distance(x, p, ring[2]))
    return _gap_energy(delta - d, k, delta)


@pytest.mark.parametrize("case", ["ridges, saddle at p", "ridges, saddle on the valley"])
@pytest.mark.parametrize("offset", [-3.0e-6, 1.0e-6])
@pytest.mark.parametrize("pieces", [5, 7])
def test_a_fan_larger_than_the_search_holds_takes_no_partner_rather_than_a_wrong_saddle(device, case, offset,
                                                                                          pieces):
    """The ridges' fan split into 30 or 42 coplanar triangles is the same surface. The
    partner search holds 32 triangles (``surface.RING``: the closest triangle's corner
    fans): with 30 at p it finds the blend of the six-triangle fan, the forces minus the
    central differences (float64) of the blended energy written out here; with 42 the
    ones left out hold the lowest pass, and a saddle found the long way round would be a
    higher one (measured before the fix: s 5.0972e-4 against 5.0895e-4 m on the valley, the
    force 4.8e-3 of f off). There the search takes no partner: the closest triangle's
    force, minus the central differences of its energy alone. (No bundled scene's surface
    comes near 32: at most 23 on planning_teardrop's tissue; a checkerboard of cells, meeting
    at edges and corners only, reaches 51.)"""
    verts6, x, delta, k, minima = _tie_case(case, offset)
    verts, triangles, original = _split_ridges(pieces)
    got = _fan_contact(device, verts, x, delta, k, triangles=triangles)[0]
    fits = pieces * 6 <= 32
    assert (got["alt"] >= 0) == fits
    # the kernels' forces gathered on the six-triangle fan's vertices; none on the others
    ft = np.zeros((len(verts6), 3))
    np.add.at(ft, original[original >= 0], got["ft"][original >= 0])
    assert np.abs(got["ft"][original < 0]).max() == 0.0
    y0 = np.vstack([np.asarray(x, np.float32)[None], np.asarray(verts6, np.float32)]).astype(np.float64)

    def energy(y):
        return _fan_blend_energy(y, minima, k, delta) if fits else _closest_energy(y, k, delta)

    grad = _central_gradient(energy, y0)
    kernel = np.vstack([got["fq"][None], ft])
    scale = np.abs(grad).max()
    print(f"{case} offset {offset:+.0e}, {6 * pieces} triangles at p: partner {got['alt']}, largest |dE/dy| "
          f"{scale:.4e} N, kernel - (-grad) {np.abs(kernel + grad).max():.3e} N")
    assert scale > 0.0
    # the same bound as the six-triangle fan's (measured there at most 5e-7 of the largest
    # component over the ridges): the wrong saddle is 4.8e-3 and 1.6e-3 of it
    np.testing.assert_allclose(kernel, -grad, atol=5e-5 * scale)


def _minimax_pass(x, verts, tris, allowed, start, starts_at, target):
    """The lowest pass [m] (float64) from triangle ``start`` (and ``starts_at``'s others,
    at the same height) to ``target`` over the triangles ``allowed``: Dijkstra on the
    largest distance from x to an edge crossed, as the docstring defines the saddle."""
    import heapq

    by_edge = {}
    for u in allowed:
        for k in range(3):
            by_edge.setdefault(tuple(sorted((tris[u][k], tris[u][(k + 1) % 3]))), []).append(u)
    best = dict(starts_at)
    heap = [(h, u) for u, h in best.items()]
    heapq.heapify(heap)
    while heap:
        h, u = heapq.heappop(heap)
        if h > best.get(u, np.inf):
            continue
        if u == target:
            return h
        for k in range(3):
            e = tuple(sorted((tris[u][k], tris[u][(k + 1) % 3])))
            cross = max(h, _segment_distance(x, verts[e[0]], verts[e[1]]))
            for o in by_edge[e]:
                if o != u and cross < best.get(o, np.inf):
                    best[o] = cross
                    heapq.heappush(heap, (cross, o))
    return np.inf


def _point_triangle_distance(x, a, b, c):
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n)
    d = (x - a) @ n
    p = x - d * n
    if all(np.cross(v1 - v0, p - v0) @ n >= 0.0 for v0, v1 in ((a, b), (b, c), (c, a))):
        return abs(d)
    return min(_segment_distance(x, a, b), _segment_distance(x, b, c), _segment_distance(x, c, a))


def _saddle_errors(device, verts, tris, q, delta):
    """The probe query and partner search of points q over triangles (verts, tris), and per
    query with a partner: |alt_s - the lowest pass over the closest triangle's corner fans|
    and |alt_d - the partner triangle's distance| [m] (float64 references), and how many
    have a lower pass outside the fans."""
    from voxcol.collision.surface import incident_triangles, new_hits
    from voxcol.kernels import surface as sk

    verts = np.asarray(verts, np.float32).astype(np.float64)  # what the kernels see
    q = np.asarray(q, np.float32).astype(np.float64)
    offsets, incident = incident_triangles(tris, len(verts))
    side = sk.TriangleSide()
    side.triangles = wp.array(tris, dtype=wp.vec3i, device=device)
    side.incident_offsets = wp.array(offsets, dtype=wp.int32, device=device)
    side.incident = wp.array(incident, dtype=wp.int32, device=device)
    law = sk.SurfaceLaw()
    law.stiffness, law.damping, law.friction, law.slip_speed = 200.0, 0.0, 0.0, 1.0e-3
    law.thickness, law.crease_blend = delta, 1
    hits = new_hits(len(q), device)
    wp.launch(sk.probe_query, dim=len(q), device=device,
              inputs=[side, wp.array(verts.astype(np.float32), dtype=wp.vec3, device=device),
                      wp.array(q.astype(np.float32), dtype=wp.vec3, device=device), 2.0 * delta, law, hits])
    best, region, alt = hits.triangle.numpy(), hits.region.numpy(), hits.alt.numpy()
    alt_s, alt_d = hits.alt_s.numpy().astype(np.float64), hits.alt_d.numpy().astype(np.float64)
    fan = [incident[offsets[v]:offsets[v + 1]] for v in range(len(verts))]
    s_err, d_err, outside = [], [], 0
    for t in np.flatnonzero(alt >= 0):
        x, b = q[t], best[t]
        starts = {b: _point_triangle_distance(x, *verts[tris[b]])}
        if 1 <= region[t] <= 3:  # an edge minimum lies in the triangles across that edge too
            i, j = tris[b][region[t] % 3], tris[b][(region[t] + 1) % 3]
            starts.update({u: starts[b] for u in fan[i] if u != b and j in tris[u]})
        ring = set(np.concatenate([fan[v] for v in tris[b]]))
        s_ring = _minimax_pass(x, verts, tris, ring, b, starts, alt[t])
        outside += _minimax_pass(x, verts, tris, range(len(tris)), b, starts, alt[t]) < s_ring
        s_err.append(abs(alt_s[t] - s_ring))
        d_err.append(abs(alt_d[t] - _point_triangle_distance(x, *verts[tris[alt[t]]])))
    return np.array(s_err), np.array(d_err), outside


def test_the_saddle_is_the_lowest_pass_on_a_random_bumpy_surface(device):
    """A 12 x 12 heightfield with random heights (+-0.3 h: concave and convex creases,
    faces sharing only a vertex, ridges) and 1500 random queries up to 1.5 delta over it:
    for every query that takes a partner, the kernels' saddle height (``Hits.alt_s``) is
    the lowest pass between the two minima over the closest triangle's corner fans, by a
    float64 Dijkstra on the largest crossed edge distance, and the partner's distance
    (``alt_d``, from the barriers) is its triangle's distance by brute force."""
    rng = np.random.default_rng(0)
    n = 12
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    verts = np.stack([ii.ravel() * H, jj.ravel() * H, rng.uniform(-0.3, 0.3, n * n) * H], 1)
    tris = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            tris += [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, b, d], [b, c, d]]
    tris = np.array(tris, np.int32)
    m = 1500
    q = np.stack([rng.uniform(2 * H, (n - 3) * H, m), rng.uniform(2 * H, (n - 3) * H, m),
                  rng.uniform(-0.15, 0.45, m) * H], 1)
    s_err, d_err, outside = _saddle_errors(device, verts, tris, q, 0.3 * H)
    print(f"{len(s_err)} partners of {m} queries: |s - lowest pass| at most {s_err.max():.2e} m, |d_b - distance| "
          f"{d_err.max():.2e} m; {outside} whose lowest pass leaves the fans")
    assert len(s_err) > 100  # the surface has creases enough to test anything
    # float32 positions up to 0.12 m (ulp 7.5e-9 m): measured 1.4e-9 m and 4.9e-9 m (2.2e-9
    # and 5.5e-9 m at most with four other surfaces and 4000 queries each); a search that
    # kept the last edge crossed instead of the highest (the positive control, run by hand)
    # was 4.0e-4 m off
    assert s_err.max() <= 3.0e-8 and d_err.max() <= 3.0e-8


def test_the_saddle_crosses_an_edge_that_more_than_two_triangles_share(device):
    """Four cells of a 2 x 2 x 2 block in a checkerboard (``Body.from_hex_mesh`` takes it):
    they meet at edges that four surface triangles share and at the centre vertex (24
    triangles there). A pass crosses such an edge into any of the others, so the kernels'
    saddle must be the float64 Dijkstra's lowest pass (``_saddle_errors``), for queries
    within 6 mm of the centre."""
    v, c = hex_grid((2, 2, 2), H)
    ijk = np.stack(np.meshgrid(*(np.arange(2),) * 3, indexing="ij"), -1).reshape(-1, 3)
    body = Body.from_hex_mesh(v, c[ijk.sum(axis=1) % 2 == 0], Material(youngs_modulus=3e3), spacing=H,
                              device=device, name="checkerboard")
    tris = body.surface_triangles_np
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    assert np.unique(edges, axis=0, return_counts=True)[1].max() == 4  # the case tested
    rng = np.random.default_rng(1)
    q = H + rng.uniform(-0.6 * H, 0.6 * H, (6000, 3))
    s_err, d_err, outside = _saddle_errors(device, body.positions_np(), tris, q, 0.2 * H)
    print(f"{len(s_err)} partners: |s - lowest pass| at most {s_err.max():.2e} m ({(s_err > 3e-8).sum()} over "
          f"3e-8 m), |d_b - distance| {d_err.max():.2e} m; {outside} whose lowest pass leaves the fans")
    assert len(s_err) > 100
    # the same float32 bound as the heightfield's (positions up to 2 cm here)
    assert s_err.max() <= 3.0e-8 and d_err.max() <= 3.0e-8
