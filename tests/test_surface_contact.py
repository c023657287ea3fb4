"""The "surface" eliminator: vertex-triangle contact both ways (voxcol.collision.surface).

References: numpy brute force over every vertex-triangle pair (float64), central
finite differences of the rule's own energy and force, the sum of forces and
torques, and a resting block that must not pass through a stretched slab."""

import numpy as np
import pytest
import warp as wp

from voxcol import Body, Material
from voxcol.collision import Collision
from voxcol.implicit import ImplicitSimulator
from voxcol.kernels import surface as surface_kernels

H = 0.01
hex_grid = point_triangle_distances = None  # conftest's, set by the autouse fixture below


@pytest.fixture(autouse=True)
def _hex(hex_mesh, triangle_distances):
    global hex_grid, point_triangle_distances
    hex_grid, point_triangle_distances = hex_mesh, triangle_distances


def _block(cells, spacing=H, origin=(0.0, 0.0, 0.0), device="cpu", stretch=(1.0, 1.0, 1.0), jitter=0.0, seed=0,
           material=None, name=None, **kw):
    """A hex block whose vertex positions are stretched per axis and jittered by
    ``jitter`` [m]; its nominal spacing stays ``spacing`` (a mapped lattice)."""
    v, c = hex_grid(cells, spacing)
    v = v * np.asarray(stretch) + np.asarray(origin)
    if jitter:
        v = v + np.random.default_rng(seed).uniform(-jitter, jitter, v.shape)
    return Body.from_hex_mesh(v, c, material or Material(youngs_modulus=3e3), spacing=spacing, device=device,
                              name=name or f"block{seed}_{origin[2]:g}", **kw)


def brute_force(points, positions, triangles, band):
    """Per point: (closest triangle or -1, its distance [m], second-closest distance)
    over every triangle, -1 where none is within ``band``."""
    tp = positions[triangles]
    best, dist, second = [], [], []
    for x in points:
        d = point_triangle_distances(x, tp)
        order = np.argsort(d, kind="stable")
        best.append(order[0] if d[order[0]] <= band else -1)
        dist.append(d[order[0]])
        second.append(d[order[1]] if len(d) > 1 else np.inf)
    return np.array(best), np.array(dist), np.array(second)


def winding_inside(points, positions, triangles):
    """True where the generalized winding number of the closed surface is > 1/2."""
    tp = positions[triangles][None] - points[:, None, None, :]
    a, b, c = tp[..., 0, :], tp[..., 1, :], tp[..., 2, :]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = np.einsum("...i,...i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("...i,...i", a, b) * lc + np.einsum("...i,...i", b, c) * la \
        + np.einsum("...i,...i", c, a) * lb
    return np.arctan2(num, den).sum(axis=1) / (2 * np.pi) > 0.5


def _check_against_brute_force(col, a, b):
    """Both directions' hits equal the brute force: the same queries within the band,
    the same distance, the same triangle unless two are tied."""
    el = col.eliminator
    band = el.band
    hits = el.hits()
    checked = 0
    for key, tri_body, query_body in (("b_on_a", a, b), ("a_on_b", b, a)):
        verts, tris, dists, _, _ = hits[key]
        xq = query_body.positions_np().astype(np.float64)[query_body.surface_vertices_np]
        xt = tri_body.positions_np().astype(np.float64)
        ref_tri, ref_d, ref_second = brute_force(xq, xt, tri_body.surface_triangles_np, band)
        got = np.full(len(xq), -1)
        got_d = np.full(len(xq), np.nan)
        pos = {v: i for i, v in enumerate(query_body.surface_vertices_np)}
        for v, t, d in zip(verts, tris, dists):
            got[pos[v]] = t
            got_d[pos[v]] = abs(d)
        # Float32 positions put a distance within ~1e-8 m of float64 (measured
        # up to 9e-9 m at 1-10 cm coordinates); points that close to the band edge
        # may go either way and are left out.
        tol = 5e-8
        clear = np.abs(ref_d - band) > tol
        assert np.array_equal(got[clear] >= 0, ref_tri[clear] >= 0), key
        found = (got >= 0) & clear
        assert found.sum() > 10, key  # the test has cases to compare
        np.testing.assert_allclose(got_d[found], ref_d[found], atol=tol, err_msg=key)
        untied = found & (ref_second - ref_d > tol)
        assert np.array_equal(got[untied], ref_tri[untied]), key
        checked += int(found.sum())
    return checked


@pytest.mark.parametrize("stretch", [(1.0, 1.0, 1.0), (2.0, 2.0, 1.0)], ids=["regular", "stretched"])
def test_detection_matches_brute_force_on_random_meshes(device, stretch):
    """A jittered (and stretched: faces 2x the nominal spacing) slab A and points
    scattered within about a spacing of its top: every pair within the band is found,
    both ways (B's scattered vertices make a random triangle mesh for A's queries)."""
    a = _block((5, 5, 2), stretch=stretch, jitter=0.2 * H, seed=1, device=device)
    b = _block((6, 6, 2), spacing=0.8 * H, origin=(0.0, 0.0, 0.02), device=device)
    rng = np.random.default_rng(2)
    top = 0.02
    pts = np.column_stack([rng.uniform(-0.005, 0.05 * stretch[0] + 0.005, b.num_vertices),
                           rng.uniform(-0.005, 0.05 * stretch[1] + 0.005, b.num_vertices),
                           top + rng.uniform(-0.6 * H, 0.6 * H, b.num_vertices)])
    b.positions.assign(pts.astype(np.float32))
    col = Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=0.15 * H,
                    check_radius=False)  # brute force checks completeness here
    col.apply()
    assert _check_against_brute_force(col, a, b) > 50


def test_detection_matches_brute_force_for_points_on_voxel_faces(device):
    """B's vertices placed exactly on voxel boundaries of the grid (x and y multiples
    of the voxel from its origin): the half-open voxel convention loses none."""
    a = _block((4, 4, 2), jitter=0.15 * H, seed=3, device=device)
    b = _block((5, 5, 1), spacing=H, origin=(0.0, 0.0, 0.02), device=device)
    col = Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=0.2 * H,
                    check_radius=False)  # brute force checks completeness here
    col.apply()
    v = col.data.voxel_size
    origin = col.data.origin
    rng = np.random.default_rng(4)
    n = b.num_vertices
    i = rng.integers(0, col.data.dims[0], n)
    j = rng.integers(0, col.data.dims[1], n)
    pts = np.column_stack([origin[0] + i * v, origin[1] + j * v, 0.02 + rng.uniform(-0.4 * H, 0.4 * H, n)])
    b.positions.assign(pts.astype(np.float32))
    col.apply()
    assert _check_against_brute_force(col, a, b) > 20


def test_signed_distance_and_normal_follow_the_outward_surface(device):
    """Sign and normal against a winding-number reference on a jittered block: points
    inside get d < 0, outside d > 0, and the normal points out of the triangle body."""
    a = _block((4, 4, 2), jitter=0.15 * H, seed=5, device=device)
    b = _block((8, 8, 1), spacing=0.5 * H, device=device)
    rng = np.random.default_rng(6)
    pts = np.column_stack([rng.uniform(0, 0.04, b.num_vertices), rng.uniform(0, 0.04, b.num_vertices),
                           0.02 + rng.uniform(-0.3 * H, 0.3 * H, b.num_vertices)])
    b.positions.assign(pts.astype(np.float32))
    col = Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=0.2 * H,
                    check_radius=False)  # brute force checks completeness here
    col.apply()
    verts, tris, d, w, n = col.eliminator.hits()["b_on_a"]
    x = b.positions_np().astype(np.float64)[verts]
    inside = winding_inside(x, a.positions_np().astype(np.float64), a.surface_triangles_np)
    clear = np.abs(d) > 1e-6  # the sign of a point on the surface is either
    assert clear.sum() > 50 and inside[clear].any() and (~inside[clear]).any()
    assert np.array_equal(d[clear] < 0, inside[clear])
    # The closest point q = sum w_k a_k and x - q = d n (n a unit vector).
    xa = a.positions_np().astype(np.float64)
    q = np.einsum("ij,ijk->ik", w, xa[a.surface_triangles_np[tris]])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    # float32 geometry: measured 3e-9 m at 1 cm coordinates.
    np.testing.assert_allclose(x - q, d[:, None] * n, atol=3e-8)


def _pressed_pair(device, jitter=0.1 * H, depth=0.6, a_thickness=None):
    """A jittered slab A and a finer block B pressed into A's top by ``depth``
    thicknesses, B's vertices offset from A's so that most hits are face interiors;
    ``a_thickness``: A's vertices' own thickness on B's triangles, as a fraction of
    the thickness (None: not given, the rule's default, half)."""
    thickness = 0.1 * H
    a = _block((4, 4, 2), jitter=jitter, seed=7, device=device)
    b = _block((3, 3, 2), spacing=0.7 * H, origin=(0.0083, 0.0061, 0.02 + thickness * (1.0 - depth)),
               jitter=jitter, seed=8, device=device)
    col = Collision(a, b, H, stiffness=200.0, damping=0.05, eliminator="surface", thickness=thickness,
                    a_thickness=None if a_thickness is None else a_thickness * thickness)
    return a, b, col


# One thickness both ways (given explicitly: the old default) and A's vertices with
# their own, half B's (the default, not given): each direction's energy, force and
# Hessian with its own law.
TWO_THICKNESSES = pytest.mark.parametrize("a_thickness", [1.0, None], ids=["one_thickness", "a_half_default"])


@TWO_THICKNESSES
def test_forces_are_minus_the_gradient_of_the_energy(device, a_thickness):
    """Central differences of the rule's energy along a random direction of every
    vertex of both bodies equal -F . p (F the recorded contact forces)."""
    a, b, col = _pressed_pair(device, a_thickness=a_thickness)
    rng = np.random.default_rng(9)
    x0 = [body.positions_np().copy() for body in (a, b)]
    p = [rng.normal(size=x.shape) for x in x0]

    def energy(s):
        for body, x, pp in zip((a, b), x0, p):
            body.positions.assign((x + s * pp).astype(np.float32))
        col.apply()
        return col.energy()

    energy(0.0)
    assert col.num_contacts > 10
    fa, fb = col.contact_force_a.numpy().astype(np.float64), col.contact_force_b.numpy().astype(np.float64)
    directional = -(np.sum(fa * p[0]) + np.sum(fb * p[1]))
    eps = 5e-6  # [m]: small against the thickness 1 mm, large against float32 steps (2e-9 m)
    fd = (energy(eps) - energy(-eps)) / (2 * eps)
    # Measured relative difference 3e-4 (8e-4 at eps = 2e-6: float32 positions).
    assert abs(fd - directional) <= 2e-3 * abs(directional)


def test_forces_and_torques_balance(device):
    """Newton's third law: the contact forces of both bodies sum to zero, and so do
    their torques about the origin (the reaction acts at the closest point)."""
    a, b, col = _pressed_pair(device)
    b.velocities.assign(np.tile(np.array([[0.01, -0.02, -0.05]], np.float32), (b.num_vertices, 1)))
    col.apply()
    fa, fb = col.contact_force_a.numpy().astype(np.float64), col.contact_force_b.numpy().astype(np.float64)
    xa, xb = a.positions_np().astype(np.float64), b.positions_np().astype(np.float64)
    scale = np.abs(fb).sum()
    assert scale > 0.1
    force = fa.sum(axis=0) + fb.sum(axis=0)
    torque = np.cross(xa, fa).sum(axis=0) + np.cross(xb, fb).sum(axis=0)
    # float32 sums of ~100 contributions: measured 2e-8 of the force scale and
    # 5e-8 of scale * H for the torque (CPU, with A's default half thickness:
    # 1.6e-8 and 1.9e-8; with one thickness both ways 1.8e-9 and 1.8e-8); a
    # reaction at the wrong point (equal thirds, the nearest corner) would be ~0.1
    # of scale * H.
    assert np.abs(force).max() <= 1e-5 * scale
    assert np.abs(torque).max() <= 1e-5 * scale * H


def _simulators(device, with_friction=False):
    a, b, col = _pressed_pair(device)
    if with_friction:
        col.eliminator.law.friction = 0.3
    bare = ImplicitSimulator([a, b], dt=1e-3)
    sim = ImplicitSimulator([a, b], [col], dt=1e-3)
    return a, b, col, sim, bare


def _contact_fd_and_product(a, b, sim, bare, p, eps=2e-6):
    """(central difference of the contact forces along p, the operator's df/dx p),
    the contact part of each: with minus without the collision (springs cancel)."""
    x0 = np.concatenate([a.positions_np(), b.positions_np()]).astype(np.float64)
    out = []
    for s in (eps, -eps):
        x = x0 + s * p
        a.positions.assign(x[:a.num_vertices].astype(np.float32))
        b.positions.assign(x[a.num_vertices:].astype(np.float32))
        out.append(sim.global_forces() - bare.global_forces())
    a.positions.assign(x0[:a.num_vertices].astype(np.float32))
    b.positions.assign(x0[a.num_vertices:].astype(np.float32))
    return (out[0] - out[1]) / (2 * eps), sim.jacobian_products(p)[0] - bare.jacobian_products(p)[0]


def test_jacobian_is_exact_on_b_rows_at_face_interiors(device):
    """One small cell B pressed into the interior of one face of A (no A vertex near
    B's triangles, B's bottom corners clear of A's diagonal): perturbing B's
    vertices, B's rows of df/dx p equal central differences of the force (there
    d = n . (x_b - a_0), n and the triangle fixed, so k min(g/delta, 1) n n^T is
    the whole derivative)."""
    thickness = 0.1 * H
    a = _block((3, 3, 1), device=device, name="slab")
    b = _block((1, 1, 1), spacing=0.36 * H, origin=(0.0122, 0.0131, H + 0.4 * thickness), device=device,
               name="cell")
    col = Collision(a, b, H, stiffness=200.0, eliminator="surface", thickness=thickness)
    sim = ImplicitSimulator([a, b], [col], dt=1e-3)
    bare = ImplicitSimulator([a, b], dt=1e-3)
    sim.global_forces()
    hits = col.eliminator.hits()
    assert len(hits["a_on_b"][0]) == 0 and len(hits["b_on_a"][0]) == 4  # one direction, B's bottom corners
    assert hits["b_on_a"][3].min() > 0.05  # face interiors
    rng = np.random.default_rng(11)
    p = np.zeros((a.num_vertices + b.num_vertices, 3))
    rows = a.num_vertices + np.arange(b.num_vertices)
    p[rows] = rng.normal(size=(len(rows), 3))
    fd, jp = _contact_fd_and_product(a, b, sim, bare, p)
    scale = np.abs(jp[rows]).max()
    assert scale > 10.0
    # Measured 2e-4 of the row scale (float32 forces differenced over 2e-6 m).
    np.testing.assert_allclose(jp[rows], fd[rows], atol=2e-3 * scale)


def test_jacobian_matches_finite_differences_on_both_bodies(device):
    """A jittered pair pressed together, every vertex perturbed: the operator's
    product against central differences of the force on both bodies' rows. What the
    rule holds fixed over a step -- the triangle's normal and the weights of the
    closest point -- contributes f dn/dx and f dw/dx, of relative size about
    g / (2 h) against f'(g) = k g / delta; the measured difference is that size."""
    a, b, col, sim, bare = _simulators(device)
    p = np.random.default_rng(12).normal(size=(a.num_vertices + b.num_vertices, 3))
    fd, jp = _contact_fd_and_product(a, b, sim, bare, p)
    for rows in (slice(0, a.num_vertices), slice(a.num_vertices, None)):
        assert np.linalg.norm(fd[rows]) > 1.0
        err = np.linalg.norm(jp[rows] - fd[rows]) / np.linalg.norm(fd[rows])
        # Measured 0.19 on A's rows, 0.12 on B's with A's default half thickness
        # (0.19 and 0.14 with one thickness both ways) (g up to 2 mm with the jitter
        # against 7-10 mm faces, and hits on edges and corners, whose transverse
        # stiffness f/|x - q| is left out too); a wrong sign or a missing body
        # would be >= 1.
        assert err < 0.3, err


@TWO_THICKNESSES
def test_exact_hessian_matches_finite_differences_on_both_bodies(device, a_thickness):
    """The same pair and direction with the operator's exact contact Hessian
    (``exact_contact_hessian``, unprojected: psd off): the normal's and the weights'
    derivatives are in, so the product follows the force's central differences
    where the fixed-normal Jacobian above is 0.14-0.19 off; projected (psd on), it
    is a PSD matrix that differs from them by what the projection removes."""
    a, b, col = _pressed_pair(device, a_thickness=a_thickness)
    bare = ImplicitSimulator([a, b], dt=1e-3, psd=False)
    sim = ImplicitSimulator([a, b], [col], dt=1e-3, psd=False)
    sim.operator.exact_contact_hessian = True
    p = np.random.default_rng(12).normal(size=(a.num_vertices + b.num_vertices, 3))
    fd, jp = _contact_fd_and_product(a, b, sim, bare, p)
    for rows in (slice(0, a.num_vertices), slice(a.num_vertices, None)):
        assert np.linalg.norm(fd[rows]) > 1.0
        err = np.linalg.norm(jp[rows] - fd[rows]) / np.linalg.norm(fd[rows])
        # Measured 4.4e-4 on A's rows and 5.2e-4 on B's (float32 forces differenced over
        # 2e-6 m; a contact that changes its feature within the step adds to it).
        assert err < 0.01, err
    slots = sim.operator.contact_jac
    assert (slots.full.numpy() != 0).sum() > 10  # the product went through the block matrices


def test_damping_acts_on_approach_only(device):
    """Every contact slot has normal damping c min(g/delta, 1) exactly when its
    relative normal speed is an approach (v_q - sum w_k v_k) . n < 0, and none when
    separating (no glue); B moving down into A has such slots, moving up fewer."""
    a, b, col, sim, bare = _simulators(device)
    n = a.num_vertices + b.num_vertices
    p = np.zeros((n, 3))
    p[a.num_vertices:] = [0.0, 0.0, 1.0]
    approaching = []
    for vz in (-0.05, 0.05):
        b.velocities.assign(np.tile(np.array([[0.0, 0.0, vz]], np.float32), (b.num_vertices, 1)))
        sim.jacobian_products(p)
        jac = sim.operator.contact_jac
        idx, w, nrm, cn = jac.idx.numpy(), jac.w.numpy(), jac.n.numpy(), jac.cn.numpy()
        live = idx[:, 0] >= 0
        v = np.concatenate([a.velocities.numpy(), b.velocities.numpy()]).astype(np.float64)
        v_rel = v[idx[live, 0]] - np.einsum("ij,ijk->ik", w[live], v[idx[live, 1:]])
        vn = np.einsum("ij,ij->i", v_rel, nrm[live])
        assert live.sum() > 10
        assert np.array_equal(cn[live] > 0, vn < 0)
        assert np.all(cn[live] <= 0.05 + 1e-9)  # c min(g/delta, 1) <= c
        approaching.append(int((vn < 0).sum()))
    assert approaching[0] > 2 * approaching[1]


def test_block_over_face_centres_does_not_slip_through_a_stretched_slab(device):
    """The issue's slip-through case: a block whose bottom vertices sit over the face
    centres of a slab with faces 2x its nominal spacing, pressed down by gravity, at
    a thin and a thick contact thickness. With the line rule at r = 0.72 h it falls
    through; here no vertex of either body ends inside the other (winding number)
    and the block rests within the thickness."""
    def make(lift):
        a = _block((4, 4, 1), stretch=(2.0, 2.0, 1.0), device=device, material=Material(youngs_modulus=1e5),
                   fixed=np.flatnonzero(hex_grid((4, 4, 1), H)[0][:, 2] < 1e-9), name="slab")
        # B's lattice shifted by half a stretched face: its bottom vertices over A's face centres.
        b = _block((2, 2, 1), spacing=2 * H, origin=(2 * H + H, 2 * H + H, H + lift), device=device,
                   material=Material(youngs_modulus=1e5, density=1000.0), name="block")
        return a, b

    for thickness in (0.02 * H, 0.3 * H):
        a, b = make(0.5 * thickness)
        load = 9.81 * float(b.masses_np.sum()) / 9  # per bottom vertex (3 x 3 of them)
        col = Collision(a, b, 2.5 * H, stiffness=8 * load / thickness, damping=0.5, eliminator="surface",
                        thickness=thickness)
        sim = ImplicitSimulator([a, b], [col], dt=2e-3, gravity=(0, 0, -9.81))
        for _ in range(150):
            sim.substep()
        xa = a.positions_np().astype(np.float64)
        xb = b.positions_np().astype(np.float64)
        assert not winding_inside(xb[b.surface_vertices_np], xa, a.surface_triangles_np).any()
        assert not winding_inside(xa[a.surface_vertices_np], xb, b.surface_triangles_np).any()
        gap = xb[:, 2].min() - xa[:, 2].max()
        # k = 8 F / delta holds a vertex's mean load F at g = delta / 2; the bottom
        # vertices carry unequal shares and A gives way: measured gaps 0.22 delta
        # (0.02 h) and 0.48 delta (0.3 h) after 0.3 s with A's default half thickness
        # (0.28 and 0.56 delta with one thickness both ways: the slab's vertices push
        # only within delta / 2 now, so the block's vertices take more of its weight,
        # deeper in their band). The band is the test's point, not a measure: resting
        # within the thickness and not through.
        assert 0.0 < gap < thickness, (thickness, gap)
    # Positive controls: the winding test sees a point in the slab, and the line rule
    # at r = 0.72 h, which the scene loader accepts, lets the block fall through.
    assert winding_inside(np.array([[0.04, 0.04, 0.5 * H]]), xa, a.surface_triangles_np).all()
    a, b = make(0.0)
    col = Collision(a, b, 0.72 * H, stiffness=8 * load / (0.1 * H), damping=0.5, eliminator="line",
                    check_radius=False)  # the case the radius rule refuses: shown falling through
    sim = ImplicitSimulator([a, b], [col], dt=2e-3, gravity=(0, 0, -9.81))
    for _ in range(150):
        sim.substep()
    assert b.positions_np()[:, 2].max() < 0.0  # below the whole slab


def test_gap_law_is_c2_and_the_kernels_energy_is_its_closed_form(device):
    """E(g) of the module docstring: the kernel's per-vertex energies equal it, its
    derivative is f(g), and f and df/dg are continuous at g = 0 and g = delta (E is
    C2). The kernels' force is -dE/dx by ``test_forces_are_minus_the_gradient...``."""
    k, delta = 300.0, 1e-3
    law = surface_kernels.SurfaceLaw()
    law.stiffness, law.damping, law.friction, law.slip_speed, law.thickness = k, 0.0, 0.0, 1e-3, delta
    g = np.linspace(-1e-3, 3e-3, 4001)  # steps of 1e-6 m, joins on the grid

    def energy(g):
        e = g - delta
        return np.where(g <= 0, 0.0, np.where(g <= delta, k * g ** 3 / (6 * delta),
                                              k * delta ** 2 / 6 + k * delta * e / 2 + k * e ** 2 / 2))

    def force(g):
        return np.where(g <= 0, 0.0, np.where(g <= delta, k * g ** 2 / (2 * delta), k * (g - delta / 2)))

    step = g[1] - g[0]
    # Central differences of a cubic/quadratic: exact up to k step^2 / 6 ~ 5e-11 N.
    np.testing.assert_allclose((energy(g[2:]) - energy(g[:-2])) / (2 * step), force(g[1:-1]), atol=1e-6)
    slope = np.diff(force(g)) / step
    for join in (0.0, delta):
        i = int(np.argmin(np.abs(g - join)))
        assert abs(force(g[i + 1]) - force(g[i - 1])) < 2 * k * step  # f continuous
        assert abs(slope[i] - slope[i - 1]) < 0.01 * k  # df/dg continuous (0 at g=0, k at delta)
    out = wp.zeros(len(g), dtype=float, device=device)
    hits = surface_kernels.Hits()
    hits.triangle = wp.zeros(len(g), dtype=wp.int32, device=device)
    d = (delta - g).astype(np.float32)
    hits.d = wp.array(d, dtype=float, device=device)
    hits.w = wp.zeros(len(g), dtype=wp.vec3, device=device)
    hits.n = wp.zeros(len(g), dtype=wp.vec3, device=device)
    hits.alt = wp.full(len(g), -1, dtype=wp.int32, device=device)  # no crease partners
    wp.launch(surface_kernels.surface_energies, dim=len(g), inputs=[hits, law, out], device=device)
    # float32 of d and E: relative 1e-6 (measured 3e-7).
    np.testing.assert_allclose(out.numpy(), energy(delta - d.astype(np.float64)), rtol=1e-5, atol=1e-13)


def test_margin_grows_when_a_step_moves_farther_and_the_frame_is_redone(device):
    """Detection covers delta + margin; when surface vertices moved farther between
    two detections than the margin, the once-per-frame check doubles it until it
    covers the motion and asks for the frame again; the restored start of the
    redone frame is not counted as motion."""
    a, b, col = _pressed_pair(device, jitter=0.0)
    el = col.eliminator
    delta = el.thickness
    assert el.margin == delta and el.band == 2 * delta
    col.apply()
    x0 = b.positions_np().copy()
    b.positions.assign((x0 + [0.0, 0.0, -3.0 * delta]).astype(np.float32))
    col.apply()
    assert col.check_overflow()  # moved 3 delta > margin delta
    assert el.margin == 4 * delta and el.margin_growths == 1
    b.positions.assign(x0.astype(np.float32))  # the caller restores the frame's start
    col.apply()
    b.positions.assign((x0 + [0.0, 0.0, -1.0 * delta]).astype(np.float32))
    col.apply()
    assert not col.check_overflow()  # 1 delta of motion (the restore jump is not counted)
    assert el.margin == 4 * delta


def test_a_move_before_the_first_detection_counts_against_the_margin(device):
    """A quasi-static load step moves its drivers at once, before it detects: the
    motion baseline starts when the Collision is made, so that first move is measured
    too. (Before, the first detection started the baseline: a flat punch jumping
    0.58 mm into a 1.67 mm slab found no contact and no check asked for more margin.)"""
    a, b, col = _pressed_pair(device, jitter=0.0)
    el = col.eliminator
    delta = el.thickness
    x0 = b.positions_np().copy()
    b.positions.assign((x0 + [0.0, 0.0, -3.0 * delta]).astype(np.float32))  # before any detection
    col.apply()
    assert col.check_overflow()  # moved 3 delta > margin delta
    assert el.margin == 4 * delta and el.margin_growths == 1
    _, b2, col2 = _pressed_pair(device, jitter=0.0)  # the control: no move before the first detection
    col2.apply()
    assert not col2.check_overflow() and col2.eliminator.margin == delta


def test_a_radius_that_cannot_reach_the_other_bodys_triangles_is_refused(device):
    """The surface rule finds B's triangles through their corners in A's grid (A's box
    plus r): a radius below band + B's triangle reach misses contacts silently (a
    review found r = 1 mm on 10 mm faces finding nothing), so it is refused."""
    a = _block((4, 4, 2), device=device)
    b = _block((2, 2, 2), spacing=0.2 * H, origin=(0.015, 0.015, 0.0199), device=device)
    with pytest.raises(ValueError, match="too small for the 'surface' rule"):
        Collision(b, a, 0.1 * H, stiffness=100.0, eliminator="surface", thickness=0.02 * H)
    Collision(b, a, 1.2 * H, stiffness=100.0, eliminator="surface", thickness=0.02 * H)  # enough


def test_the_margin_sees_motion_across_frames_of_one_step(device):
    """Motion between detections is measured across frame boundaries too: with one
    step a frame and 3 delta of motion a step the margin must grow (a review found it
    reset every frame, so it never grew; only a recomputed frame restarts it)."""
    from voxcol import Simulator, lattice

    slab = lattice.slab((0.04, 0.04, 0.02), 0.004, Material(youngs_modulus=3e3), name="slab", device=device)
    cyl = lattice.cylinder(0.008, 0.01, 0.004, Material(youngs_modulus=3e5), center=(0, 0, 0.02), name="ind",
                           device=device)
    col = Collision(cyl, slab, 0.004, stiffness=100.0, eliminator="surface", check_radius=False)
    dt = 1e-4
    sim = Simulator([slab, cyl], [col], dt=dt, gravity=(0, 0, 0), check_stability=False)
    v = np.zeros((cyl.num_vertices, 3), np.float32)
    v[:, 2] = -3 * col.eliminator.thickness / dt  # 3 delta a step
    margin0 = col.eliminator.margin
    grew = []
    for _ in range(3):
        cyl.velocities.assign(v)
        sim.substep()
        grew.append(col.check_overflow())
    assert any(grew) and col.eliminator.margin >= 3 * col.eliminator.thickness > margin0


@TWO_THICKNESSES
def test_own_contacts_are_the_vertices_within_the_thickness_by_brute_force(device, a_thickness):
    """``own_contacts`` marks exactly the surface vertices of either body whose own
    closest-point distance to the other surface is under its direction's thickness
    (numpy brute force, outside the other body); the triangle corners that only take a
    share of a reaction carry force but are not marked; ``num_contacts`` (a device
    count) is the number marked."""
    a, b, col = _pressed_pair(device, a_thickness=a_thickness)
    col.apply()
    own_a, own_b = col.own_contacts()
    el = col.eliminator
    for body, other, own, force, delta in ((b, a, own_b, col.contact_force_b, el.thickness),
                                           (a, b, own_a, col.contact_force_a, el.a_thickness)):
        sv = body.surface_vertices_np
        x = body.positions_np().astype(np.float64)
        xo = other.positions_np().astype(np.float64)
        _, dist, _ = brute_force(x[sv], xo, other.surface_triangles_np, np.inf)
        inside = winding_inside(x[sv], xo, other.surface_triangles_np)
        # Signed: inside the other body a vertex is past the surface, within the band.
        expect = np.zeros(body.num_vertices, dtype=bool)
        expect[sv] = inside | (dist < delta)
        clear = np.abs(dist - delta) > 5e-8  # float32: as _check_against_brute_force
        assert np.array_equal(own[sv][clear], expect[sv][clear])
        assert not own[np.setdiff1d(np.arange(body.num_vertices), sv)].any()
        carrying = np.linalg.norm(force.numpy(), axis=1) > 0
        assert np.all(carrying[own])  # every own contact carries force ...
        assert (carrying & ~own).any()  # ... and some corners carry a share only
    assert own_a.sum() > 3 and own_b.sum() > 3
    assert col.num_contacts == int(own_a.sum() + own_b.sum())


def test_a_thickness_below_float32_resolution_is_refused(device):
    """At 10 m from the origin float32 steps are 9.5e-7 m: a thickness of 1e-6 m is
    within rounding of the distances the rule measures, and is refused by name; so is
    an a_thickness there, by its own name (10 steps, 9.5e-6 m, is the least taken)."""
    a = _block((2, 2, 2), origin=(10.0, 0.0, 0.0), device=device, name="far_a")
    b = _block((2, 2, 2), origin=(10.0, 0.0, 0.021), device=device, name="far_b")
    with pytest.raises(ValueError, match=r"^thickness 1e-06 m is below the float32 resolution"):
        Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=1e-6)
    with pytest.raises(ValueError, match=r"^a_thickness 5e-06 m is below the float32 resolution"):
        Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=2e-5, a_thickness=5e-6)
    # 21 steps, and its default a_thickness half that, 10.5 steps: accepted.
    Collision(a, b, H, stiffness=100.0, eliminator="surface", thickness=2e-5)


def test_a_detection_at_the_same_positions_is_skipped_and_changes_nothing(monkeypatch):
    """On the CPU, ``apply`` and ``energy`` at the positions of the last detection (same
    grid and band) reuse its hits: the forces and the energy are bitwise those of a
    new pair detecting from scratch; a move of one vertex by 1e-7 m detects anew
    (the control), and so do a wider band and a changed law."""
    a, b, col = _pressed_pair("cpu")
    calls = []
    detect = col.eliminator.detect
    monkeypatch.setattr(col.eliminator, "detect", lambda *args: (calls.append(1), detect(*args))[1])

    def fresh():
        ref = Collision(a, b, H, stiffness=200.0, damping=0.05, eliminator="surface", thickness=col.eliminator.thickness)
        ref.eliminator.margin = col.eliminator.margin
        ref.apply()
        return ref.contact_force_a.numpy().copy(), ref.contact_force_b.numpy().copy(), ref.energy()

    col.apply()
    assert len(calls) == 1 and col.num_contacts > 10
    fa, fb = col.contact_force_a.numpy().copy(), col.contact_force_b.numpy().copy()
    e = col.energy()
    col.apply()
    assert len(calls) == 1  # both skipped
    ref = fresh()
    assert np.array_equal(col.contact_force_a.numpy(), ref[0]) and np.array_equal(fa, ref[0])
    assert np.array_equal(col.contact_force_b.numpy(), ref[1]) and np.array_equal(fb, ref[1])
    assert col.energy() == e == ref[2]
    x = b.positions_np().copy()
    x[0, 2] += 1e-7
    b.positions.assign(x)
    col.apply()
    assert len(calls) == 2
    ref = fresh()
    assert np.array_equal(col.contact_force_b.numpy(), ref[1]) and col.energy() == ref[2]
    col.eliminator.margin *= 2.0
    col.energy()
    assert len(calls) == 3
    col.eliminator.law.stiffness = 2.0 * col.eliminator.law.stiffness  # any field of the law detects anew
    col.apply()
    assert len(calls) == 4


@pytest.mark.parametrize("a_thickness", [1.0, 0.5, None], ids=["one_thickness", "a_half", "a_default"])
def test_a_vertices_take_their_own_thickness(device, a_thickness):
    """A's vertices against B's triangles act within ``a_thickness``: one small cell A
    held with its four bottom corners at d = 0.75 and 0.25 thickness over the interior
    of B's top face (no B vertex near A's triangles), the force on each corner against
    the closed form f = k g^2 / (2 delta_A), g = delta_A - d (zero for d >= delta_A),
    along B's outward normal +z."""
    thickness, k = 0.1 * H, 200.0
    delta_a = 0.5 * thickness if a_thickness is None else a_thickness * thickness  # the default: half
    for ratio in (0.75, 0.25):
        d = ratio * thickness
        b = _block((3, 3, 1), device=device, name="slab")
        a = _block((1, 1, 1), spacing=0.36 * H, origin=(0.0122, 0.0131, H + d), device=device, name="cell")
        col = Collision(a, b, H, stiffness=k, eliminator="surface", thickness=thickness,
                        a_thickness=None if a_thickness is None else delta_a)
        col.apply()
        hits = col.eliminator.hits()
        assert len(hits["b_on_a"][0]) == 0  # one direction only: A's bottom corners on B's face
        bottom = np.flatnonzero(np.isclose(a.positions_np()[:, 2], H + d, atol=1e-7))
        assert len(bottom) == 4
        f = col.contact_force_a.numpy().astype(np.float64)
        g = max(delta_a - d, 0.0)
        expect = k * g * g / (2.0 * delta_a)
        # float32 positions: d is exact to ~1e-9 m of 2.5e-4 m, so f to ~1e-5 relative
        np.testing.assert_allclose(f[bottom, 2], expect, rtol=1e-4, atol=1e-9)
        np.testing.assert_allclose(f[bottom, :2], 0.0, atol=1e-6 * max(expect, 1e-3))
        # the reaction on B balances it
        np.testing.assert_allclose(col.contact_force_b.numpy().astype(np.float64).sum(axis=0)[2], -4 * expect,
                                   rtol=1e-4, atol=1e-8)


def test_a_pair_without_a_thickness_takes_half_the_thickness(monkeypatch):
    """The default delta_A is delta / 2 (``surface.A_THICKNESS_FRACTION``): a pair built
    without ``a_thickness`` (Collision, SurfaceEliminator, make_eliminator) has it, and
    its forces are those of a pair given delta / 2, bit for bit. The control: a pair
    given ``a_thickness = thickness`` reproduces bit for bit the forces of the old
    default, one law both ways (the default rule put back to delta, monkeypatched at
    its one place), and those differ from the new default's (A's vertices push within
    a band twice as thick), so the comparison can fail."""
    from voxcol.collision import SurfaceEliminator, make_eliminator
    from voxcol.collision import surface as surface_module

    assert surface_module.A_THICKNESS_FRACTION == 0.5
    for el in (SurfaceEliminator(100.0, thickness=3e-4), make_eliminator("surface", 100.0, reach=H, thickness=3e-4)):
        assert el.a_thickness == 1.5e-4 and el.thickness == 3e-4

    def forces(a_thickness):
        a, b, col = _pressed_pair("cpu", a_thickness=a_thickness)
        col.apply()
        hits = col.eliminator.hits()
        assert len(hits["a_on_b"][0]) > 0 and len(hits["b_on_a"][0]) > 0  # both directions act
        return col, col.contact_force_a.numpy(), col.contact_force_b.numpy()

    col, fa, fb = forces(None)
    el = col.eliminator
    assert el.a_thickness == 0.5 * el.thickness
    assert el.side_thickness(el._pair.to_a) == 0.5 * el.thickness and el.side_thickness(el._pair.to_b) == el.thickness
    _, fa_half, fb_half = forces(0.5)
    assert np.array_equal(fa, fa_half) and np.array_equal(fb, fb_half)

    col_one, fa_one, fb_one = forces(1.0)
    assert col_one.eliminator.side_law(col_one.eliminator._pair.to_a) is col_one.eliminator.law
    with monkeypatch.context() as m:
        m.setattr(surface_module, "default_a_thickness", lambda thickness: thickness)  # the old rule
        _, fa_old, fb_old = forces(None)
    assert np.array_equal(fa_one, fa_old) and np.array_equal(fb_one, fb_old)
    assert not np.array_equal(fa_one, fa) and not np.array_equal(fb_one, fb)


def test_queries_split_over_threads_find_the_same_hits_bit_for_bit(monkeypatch):
    """The surface queries split over a worker pool (``query_pool``: query k + i T on
    thread k) write every field of the hits exactly as one launch over all queries
    does, with and without the crease blend, on a pressed pair with hits on both
    sides."""
    from voxcol.collision import surface as surface_module
    from voxcol.parallel import WorkerPool

    monkeypatch.setattr(surface_module, "MIN_SPLIT_QUERIES", 1)  # the pair is small: split it anyway
    a, b, col = _pressed_pair("cpu")
    pool = WorkerPool(2)
    el = col.eliminator
    try:
        for blend in (0, 1):
            el.law.crease_blend = blend
            found = []
            for query_pool in (None, lambda: pool):
                el.query_pool = query_pool
                col._forget_detection()
                col.apply()
                found.append([getattr(side.hits, name).numpy().copy() for side in el._pair.sides
                              for name in side.hits._cls.vars])
            assert all(np.array_equal(x, y) for x, y in zip(*found))
            tri = [h for h in found[1][::len(found[1]) // 2]]  # each side's triangle ids
            assert all((t >= 0).sum() > 5 for t in tri)
    finally:
        pool.close()
