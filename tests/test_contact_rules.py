"""The contact rules (``line_rule``, ``normal_rule``, ``plane3_rule`` in kernels/penalty.py,
``wall_rule`` in kernels/pressure.py): each gives a contact's force, Jacobian data and
elastic energy at once, and the force, energy and Jacobian kernels all call it. Checked
here against finite differences on small jittered lattices with real detected contacts,
the contact set held fixed (no re-detection while positions vary):

* the elastic force is minus the energy gradient where the rule is exact: B's rows of
  every rule (where the detection taper is 1), A's rows of "line", the A vertex of a
  "normal" contact, the three A vertices of a "plane3" contact whose B vertex projects
  inside their triangle;
* the product of the Jacobian data is the derivative of the force on B's rows (both
  bodies' rows for "line");
* the pair rules' forces sum to zero.

What is not exact, by design (the rule holds n, the weights and the taper fixed): the
taper band, the "normal" energy's dependence on the A vertex's 1-ring (its normal moves
with it, the ring gets no force), and both plane rules' Jacobian on A's rows; the tests
measure the last two gaps as positive controls.
"""

import numpy as np
import pytest
import warp as wp

from voxcol import Material
from voxcol.collision import Collision
from voxcol.kernels import implicit as ik
from voxcol.kernels import penalty as pk
from voxcol.kernels import pressure as prk
from voxcol.lattice import slab

H = 0.01
K = 500.0  # [N/m]
RADIUS = H
EPS = 2.0e-6  # [m]: float32 positions near 1 cm have a step of 1e-9 m
SOFT = Material(youngs_modulus=3e3, density=1000.0)
PAIR_RULES = ["line", "normal", "plane3"]
SEEDS = [0, 1, 2]


def _f32(x):
    return np.asarray(x, dtype=np.float32)


class Rig:
    """Two small lattices, B's cube pressed a quarter spacing into A's top face at a
    random offset, every vertex jittered; one detection, then kernels launched by hand."""

    def __init__(self, rule, seed, device, damping=0.0, friction=0.0):
        rng = np.random.default_rng(seed)
        a = slab((0.03, 0.03, 0.01), H, SOFT, center=(0.0, 0.0, 0.0), fix_bottom=False, name="a", device=device)
        off = rng.uniform(-0.5 * H, 0.5 * H, 2)
        b = slab((H, H, H), H / 2, SOFT, center=(off[0], off[1], 0.75 * H), fix_bottom=False, name="b",
                 device=device)
        for body in (a, b):
            x = body.positions.numpy().astype(np.float64)
            body.positions.assign(_f32(x + rng.normal(scale=0.04 * H, size=x.shape)))
        self.rule, self.device, self.a, self.b = rule, device, a, b
        self.col = Collision(a, b, RADIUS, stiffness=K, damping=damping, friction=friction, eliminator=rule,
                             check_radius=False)
        det = self.col.detector
        det.detect(a.positions, b.positions)
        assert self.col.num_contacts > 0
        self.xa = a.positions.numpy().astype(np.float64)
        self.xb = b.positions.numpy().astype(np.float64)
        self.normals0 = wp.clone(self.col.eliminator.outward_normals(a))
        self.na, self.nb = a.num_vertices, b.num_vertices

    # -- launches ------------------------------------------------------------------------
    def _inputs(self, fixed_normals):
        """(threads, [rule id, PairArrays]) of the rule's kernels, A's normals held at
        their start values when ``fixed_normals``."""
        det, a, b, el = self.col.detector, self.a, self.b, self.col.eliminator
        q = el.pair_arrays(det, a, b)
        if fixed_normals and el.uses_normals:
            q.normals_a = self.normals0
        return el.slot_count(det), [int(el.kind), q]

    def _set(self, xa, xb):
        self.a.positions.assign(_f32(xa))
        self.b.positions.assign(_f32(xb))

    def forces(self, xa=None, xb=None, fixed_normals=True):
        """(f_A, f_B) [N] of the held contact set at the given positions."""
        self._set(self.xa if xa is None else xa, self.xb if xb is None else xb)
        dim, inputs = self._inputs(fixed_normals)
        out = [wp.zeros(n, dtype=wp.vec3, device=self.device) for n in (self.na, self.nb, self.na, self.nb)]
        wp.launch(pk.pair_forces, dim=dim, inputs=inputs, outputs=out, device=self.device)
        fa, fb, ra, rb = (o.numpy().astype(np.float64) for o in out)
        np.testing.assert_array_equal(fa, ra)  # the record is the force
        np.testing.assert_array_equal(fb, rb)
        return fa, fb

    def energies(self, xa=None, xb=None, fixed_normals=True):
        """Per-contact elastic energy [J]."""
        self._set(self.xa if xa is None else xa, self.xb if xb is None else xb)
        dim, inputs = self._inputs(fixed_normals)
        e = wp.zeros(dim, dtype=float, device=self.device)
        wp.launch(pk.pair_energy, dim=dim, inputs=inputs + [e], device=self.device)
        return e.numpy().astype(np.float64)

    def jacobian(self):
        """The Jacobian kernel's slots at the held positions (exact: psd off)."""
        self._set(self.xa, self.xb)
        dim, inputs = self._inputs(True)
        jac = _contact_jac(dim, self.device)
        pdiag = wp.zeros(self.na + self.nb, dtype=wp.mat33, device=self.device)
        wp.launch(ik.pair_contact_jacobians, dim=dim, inputs=inputs + [0, self.na, 0, 0, 1.0, 0.0, jac, pdiag],
                  device=self.device)
        return jac

    def stiffness_product(self, jac, ua, ub):
        """df/dx u [N] from the slots: minus the product K u of ``contact_product``."""
        y = _product(jac, np.concatenate([ua, ub]), self.device)
        return y[: self.na], y[self.na:]

    # -- which rows are exact --------------------------------------------------------------
    def exact_b_vertices(self):
        """B vertices whose contact is in the taper's flat part (partner nearer than
        0.75 r, with a margin far above EPS) and overlaps by more than 1e-5 m: there
        the rule's n does not depend on x_B (all B vertices for "line")."""
        det = self.col.detector
        vb = det.vertices_b.numpy()
        if self.rule == "line":
            return np.unique(det.pairs()[:, 1])
        dist = det.contacts.nearest_distance.numpy()[: det.num_b]
        e = self.energies()
        ok = (det.contacts.nearest.numpy()[: det.num_b] >= 0) & (dist < 0.74 * self.col.reach) & (
            e > 0.5 * K * 1e-5 ** 2)
        return vb[ok]


def _contact_jac(slots, device):
    jac = ik.ContactJac()
    jac.idx = wp.full(slots, wp.vec4i(-1, -1, -1, -1), dtype=wp.vec4i, device=device)
    jac.w = wp.zeros(slots, dtype=wp.vec3, device=device)
    jac.n = wp.zeros(slots, dtype=wp.vec3, device=device)
    for key in ("kn", "kt", "cn", "cf"):
        setattr(jac, key, wp.zeros(slots, dtype=float, device=device))
    jac.full = wp.zeros(slots, dtype=wp.int32, device=device)  # no slot carries a block matrix here
    jac.hess = wp.zeros((slots, 10), dtype=wp.mat33, device=device)
    return jac


def _product(jac, u, device, ck=1.0, cc=0.0):
    """-(ck K + cc C) u from ``contact_product``: the derivative of the force along u."""
    uw = wp.array(_f32(u), dtype=wp.vec3, device=device)
    y = wp.zeros_like(uw)
    wp.launch(ik.contact_product, dim=jac.idx.shape[0], inputs=[jac, uw, ck, cc, y], device=device)
    return -y.numpy().astype(np.float64)


def _steps(x, v, c):
    """x with coordinate (v, c) moved by +EPS and -EPS, and the step they really are in float32."""
    xp, xm = x.copy(), x.copy()
    xp[v, c] += EPS
    xm[v, c] -= EPS
    return xp, xm, float(_f32(xp[v, c])) - float(_f32(xm[v, c]))


def _energy_gradient(energy, x, rows):
    """Central differences of the summed energy over the coordinates of ``rows`` of x."""
    g = np.zeros((len(rows), 3))
    for j, v in enumerate(rows):
        for c in range(3):
            xp, xm, step = _steps(x, v, c)
            g[j, c] = (energy(xp).sum() - energy(xm).sum()) / step
    return g


def _rel_err(got, want):
    """Largest deviation over the largest entry of ``want``."""
    return np.abs(got - want).max() / np.abs(want).max()


# -- (a) force = -dE/dx ---------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("rule", PAIR_RULES)
def test_elastic_force_on_b_is_minus_the_energy_gradient(rule, seed, device):
    rig = Rig(rule, seed, device)
    rows = rig.exact_b_vertices()
    assert len(rows) >= 3, rows
    _, fb = rig.forces()
    grad = _energy_gradient(lambda x: rig.energies(xb=x), rig.xb, rows)
    assert np.abs(fb[rows]).max() > 0.1 * K * 0.25 * H  # real contacts: about k times a quarter spacing
    # measured <= 3.2e-4 (float32 energies over a 4e-6 m step); 2e-3 leaves room for other seeds and CUDA
    assert _rel_err(-grad, fb[rows]) < 2e-3


@pytest.mark.parametrize("seed", SEEDS)
def test_line_energy_is_half_k_overlap_squared_and_exact_on_a(seed, device):
    rig = Rig("line", seed, device)
    # the energy against the detector's own distances (numpy, float64)
    d = rig.col.detector.distances()
    e = rig.energies()
    # float32 r - d loses digits: measured 2e-5
    np.testing.assert_allclose(e[: len(d)], 0.5 * K * (RADIUS - d) ** 2, rtol=1e-4)
    assert np.all(e[len(d):] == 0.0)
    fa, _ = rig.forces()
    rows = np.unique(rig.col.detector.pairs()[:, 0])
    grad = _energy_gradient(lambda x: rig.energies(xa=x), rig.xa, rows)
    assert _rel_err(-grad, fa[rows]) < 2e-3  # measured <= 1.1e-4, as on B's rows


def _a_side(rig, fixed_normals=True, unclamped=False):
    """For every contact whose B vertex is exact (``exact_b_vertices``; for plane3 with
    ``unclamped`` also all three weights > 0): minus the finite-difference gradient of
    that contact's own energy in its A vertices, and the force -w_k f_B the rule puts
    there. The force kernel's A side is checked to be that scatter."""
    jac = rig.jacobian()
    idx, w = jac.idx.numpy(), jac.w.numpy()
    fa, fb = rig.forces()
    scatter = np.zeros_like(fa)
    exact_b = set(rig.exact_b_vertices().tolist())
    got, want = [], []
    for t in np.flatnonzero(idx[:, 0] >= 0):
        b = idx[t, 0] - rig.na
        rows = [int(a) for a in idx[t, 1:] if a >= 0]
        for k, a in enumerate(rows):
            scatter[a] -= w[t, k] * fb[b]
        if b not in exact_b or (unclamped and not (len(rows) == 3 and np.all(w[t] > 0.0))):
            continue
        g = _energy_gradient(lambda x: rig.energies(xa=x, fixed_normals=fixed_normals)[[t]], rig.xa, rows)
        got.append(-g)
        want.append(-w[t, : len(rows), None] * fb[b])
    np.testing.assert_allclose(fa, scatter, rtol=1e-5, atol=1e-7 * np.abs(fa).max())  # float32 sums
    assert len(got) >= 3
    return np.concatenate(got), np.concatenate(want)


@pytest.mark.parametrize("seed", SEEDS)
def test_normal_force_on_a_is_exact_but_its_neighbours_get_none(seed, device):
    """A's vertex normal (the sum of its surface triangles' area vectors, the vector
    area of its closed 1-ring) does not move with the vertex itself, so -f on the A
    vertex is exact whether the normals are held or follow A. It moves with the ring's
    vertices, though, which the rule gives no force: those rows of -dE/dx are missing."""
    rig = Rig("normal", seed, device)
    for fixed in (True, False):
        got, want = _a_side(rig, fixed_normals=fixed)
        assert _rel_err(got, want) < 2e-3  # measured <= 3.2e-4
    # Positive control: the energy's gradient in the 1-ring of each exact contact's A vertex
    jac = rig.jacobian()
    idx = jac.idx.numpy()
    _, fb = rig.forces()
    exact_b = set(rig.exact_b_vertices().tolist())
    tris = rig.a.surface_triangles_np
    ring_grad, scale = [], []
    for t in np.flatnonzero(idx[:, 0] >= 0):
        b, ia = idx[t, 0] - rig.na, idx[t, 1]
        if b not in exact_b:
            continue
        ring = np.setdiff1d(np.unique(tris[np.any(tris == ia, axis=1)]), [ia])
        g = _energy_gradient(lambda x: rig.energies(xa=x, fixed_normals=False)[[t]], rig.xa, ring)
        ring_grad.append(np.abs(g).max())
        scale.append(np.abs(fb[b]).max())
    # measured 0.14 to 0.22 of the contact's force over the seeds
    assert max(ring_grad) > 0.05 * max(scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_plane3_force_on_a_is_exact_where_b_projects_inside_the_triangle(seed, device):
    """With B's foot point inside the triangle (weights unclamped) the signed distance
    to the plane has the gradient -w_k n in its vertices (the plane turns about the foot
    point), so -w_k f is exact although n moves with A; with a weight clamped it is not."""
    rig = Rig("plane3", seed, device)
    got, want = _a_side(rig, unclamped=True)
    assert _rel_err(got, want) < 3e-3  # measured <= 7.4e-4


# -- (b) Jacobian data = df/dx ------------------------------------------------------------------
def _force_difference(rig, ua, ub):
    """f(x + EPS u) - f(x - EPS u) and the step 2 EPS u as float32 really took it."""
    xap, xam = rig.xa + EPS * ua, rig.xa - EPS * ua
    xbp, xbm = rig.xb + EPS * ub, rig.xb - EPS * ub
    fap, fbp = rig.forces(xap, xbp)
    fam, fbm = rig.forces(xam, xbm)
    da = _f32(xap).astype(np.float64) - _f32(xam).astype(np.float64)
    db = _f32(xbp).astype(np.float64) - _f32(xbm).astype(np.float64)
    return fap - fam, fbp - fbm, da, db


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("rule", PAIR_RULES)
def test_jacobian_product_is_the_force_derivative_on_b(rule, seed, device):
    rig = Rig(rule, seed, device)
    rng = np.random.default_rng(10 + seed)
    ua = rng.normal(size=(rig.na, 3)) if rule == "line" else np.zeros((rig.na, 3))
    ub = rng.normal(size=(rig.nb, 3))
    jac = rig.jacobian()
    dfa, dfb, da, db = _force_difference(rig, ua, ub)
    ya, yb = rig.stiffness_product(jac, da, db)
    rows = rig.exact_b_vertices()
    assert np.abs(dfb[rows]).max() > 0
    # measured <= 2.7e-4 (float32 forces over a 4e-6 m step), 1.8e-4 on A's rows;
    # 3e-3 leaves room for other seeds and CUDA
    assert _rel_err(yb[rows], dfb[rows]) < 3e-3
    if rule == "line":
        # the line rule is exact on both bodies, its negative transverse term included
        assert _rel_err(ya, dfa) < 3e-3
        assert np.abs(jac.kt.numpy()).max() > 0.1 * K


@pytest.mark.parametrize("rule", ["normal", "plane3"])
def test_plane_rules_jacobian_misses_the_turning_of_n_on_a(rule, device):
    """Positive control of the check above: moving A, the plane rules' force changes
    through n too (A's vertex normal, or the plane of three A vertices), which the data
    hold fixed. Measured off by 0.56 (normal) and 1.04 (plane3) of the largest row."""
    rig = Rig(rule, 0, device)
    rng = np.random.default_rng(20)
    ua = rng.normal(size=(rig.na, 3))
    jac = rig.jacobian()
    xap, xam = rig.xa + EPS * ua, rig.xa - EPS * ua
    fap, _ = rig.forces(xap, rig.xb, fixed_normals=False)
    fam, _ = rig.forces(xam, rig.xb, fixed_normals=False)
    da = _f32(xap).astype(np.float64) - _f32(xam).astype(np.float64)
    ya, _ = rig.stiffness_product(jac, da, np.zeros((rig.nb, 3)))
    assert _rel_err(ya, fap - fam) > 0.1


# -- (c) Newton's third law -------------------------------------------------------------------
@pytest.mark.parametrize("rule", PAIR_RULES)
def test_pair_forces_sum_to_zero_with_damping_and_friction(rule, device):
    rig = Rig(rule, 3, device, damping=0.3, friction=0.4)
    rng = np.random.default_rng(4)
    rig.b.velocities.assign(_f32(rng.normal(0, 0.05, (rig.nb, 3))))
    rig.a.velocities.assign(_f32(rng.normal(0, 0.05, (rig.na, 3))))
    fa, fb = rig.forces()
    total = fa.sum(axis=0) + fb.sum(axis=0)
    scale = np.abs(fb).sum()
    assert scale > 0
    assert np.abs(total).max() < 1e-6 * scale  # float32 sums: measured <= 1.9e-8


# -- the wall -----------------------------------------------------------------------------------
class Wall:
    """A jittered lattice partly behind a tilted plane, through ``wall_rule``'s kernels."""

    def __init__(self, device, damping=0.0):
        rng = np.random.default_rng(5)
        self.body = slab((0.02, 0.02, 0.01), H / 2, SOFT, center=(0.0, 0.0, 0.0), fix_bottom=False,
                         device=device)
        x = self.body.positions.numpy().astype(np.float64)
        self.x = x + rng.normal(scale=0.04 * H, size=x.shape)
        n = np.array([0.2, -0.1, 1.0])
        self.normal = n / np.linalg.norm(n)
        self.point = np.array([0.0, 0.0, -0.3 * H])
        self.device, self.damping = device, damping
        self.indices = self.body.surface_vertices
        self.n = self.body.num_vertices

    def inputs(self, x):
        self.body.positions.assign(_f32(x))
        b = self.body
        w = prk.Wall()
        w.indices, w.positions, w.velocities = self.indices, b.positions, b.velocities
        w.point, w.normal, w.stiffness, w.damping = wp.vec3(*self.point), wp.vec3(*self.normal), K, self.damping
        return [w]

    def forces(self, x):
        f = wp.zeros(self.n, dtype=wp.vec3, device=self.device)
        total = wp.zeros(1, dtype=wp.vec3, device=self.device)
        wp.launch(prk.apply_plane_wall, dim=self.indices.shape[0], inputs=self.inputs(x), outputs=[f, total],
                  device=self.device)
        f = f.numpy().astype(np.float64)
        np.testing.assert_allclose(total.numpy()[0], f.sum(axis=0), rtol=1e-5, atol=1e-9)  # float32 sums
        return f

    def energies(self, x):
        e = wp.zeros(self.indices.shape[0], dtype=float, device=self.device)
        wp.launch(prk.wall_energy, dim=self.indices.shape[0], inputs=self.inputs(x) + [e], device=self.device)
        return e.numpy().astype(np.float64)

    def jacobian(self, cc=0.0):
        slots = self.indices.shape[0]
        jac = _contact_jac(slots, self.device)
        pdiag = wp.zeros(self.n, dtype=wp.mat33, device=self.device)
        wp.launch(ik.wall_jacobians, dim=slots, inputs=self.inputs(self.x) + [0, 0, 1.0, cc, jac, pdiag],
                  device=self.device)
        return jac


def test_wall_force_energy_and_jacobian(device):
    wall = Wall(device)
    depth = (wall.x - wall.point) @ wall.normal
    surface = wall.indices.numpy()
    behind = surface[depth[surface] < -1e-5]
    assert len(behind) >= 4
    # energy k d^2 / 2 behind the plane, nothing in front (numpy, float64)
    e = wall.energies(wall.x)
    # measured 1.1e-6 behind, exactly 0 in front
    np.testing.assert_allclose(e, 0.5 * K * np.minimum(depth[surface], 0.0) ** 2, rtol=1e-4, atol=1e-14)
    f = wall.forces(wall.x)
    grad = _energy_gradient(wall.energies, wall.x, behind)
    assert _rel_err(-grad, f[behind]) < 2e-3  # measured 2.8e-4
    rng = np.random.default_rng(6)
    u = rng.normal(size=(wall.n, 3))
    xp, xm = wall.x + EPS * u, wall.x - EPS * u
    df = wall.forces(xp) - wall.forces(xm)
    dx = _f32(xp).astype(np.float64) - _f32(xm).astype(np.float64)
    y = _product(wall.jacobian(), dx, device)
    inside = behind  # a vertex within EPS of the plane would straddle the kink
    assert _rel_err(y[inside], df[inside]) < 3e-3  # measured 1.7e-4


def test_wall_damping_acts_on_approach_and_its_jacobian_is_c_nn(device):
    wall = Wall(device, damping=0.5)
    rng = np.random.default_rng(7)
    v = rng.normal(0, 0.05, (wall.n, 3))
    wall.body.velocities.assign(_f32(v))
    surface = wall.indices.numpy()
    depth = (wall.x - wall.point) @ wall.normal
    vn = v @ wall.normal
    f = wall.forces(wall.x)
    expect = np.zeros_like(f)
    behind = surface[depth[surface] < 0.0]
    expect[behind] = ((-K * depth[behind] - 0.5 * np.minimum(vn[behind], 0.0))[:, None] * wall.normal)
    np.testing.assert_allclose(f, expect, rtol=1e-5, atol=1e-9)  # float32: measured 1.4e-7
    # df/dv along u from the slots: -c n n^T on the approaching vertices behind the plane
    jac = wall.jacobian(cc=1.0)
    u = rng.normal(size=(wall.n, 3))
    y = _product(jac, u, device, ck=0.0, cc=1.0)
    approach = behind[vn[behind] < 0.0]
    assert len(approach) >= 2
    want = np.zeros_like(u)
    want[approach] = -0.5 * (u[approach] @ wall.normal)[:, None] * wall.normal
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-9)  # float32: measured 7e-8
