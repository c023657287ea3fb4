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


@pytest.fixture(autouse=True)
def _hex(hex_mesh):
    global hex_grid
    hex_grid = hex_mesh


def _rotation_corner_down() -> np.ndarray:
    """A rotation that turns the unit cube's diagonal (1, 1, 1) to -z: corner 0 lowest."""
    a = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)
    b = np.array([0.0, 0.0, -1.0])
    v, c = np.cross(a, b), float(a @ b)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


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
    vb = vb @ _rotation_corner_down().T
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
