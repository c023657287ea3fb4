"""ImplicitSimulator: the linearly implicit backward-Euler step, its operator and CG."""

import logging

import numpy as np
import pytest
import warp as wp

from voxcol import Body, Material
from voxcol.collision import Collision
from voxcol.drivers import KinematicDriver, TranslationPath
from voxcol.implicit import ImplicitSimulator
from voxcol.kernels import cells as cell_kernels
from voxcol.kernels import springs as spring_kernels
from voxcol.lattice import slab
from voxcol.simulator import Simulator

H = 0.01
LAWS = {
    "linear": Material(youngs_modulus=3e3),
    "cubic": Material(youngs_modulus=3e3, law="cubic", cubic_coefficient=20.0),
    "exponential": Material(youngs_modulus=3e3, law="exponential", exponential_rate=8.0),
    "bilinear": Material(youngs_modulus=3e3, law="bilinear", knee_strain=0.03, knee_stiffness_ratio=4.0),
}


def _energy(sim, gravity=np.zeros(3)):
    """Kinetic + elastic + gravitational energy [J] of all bodies."""
    e = 0.0
    for b in sim.bodies:
        v = b.velocities.numpy().astype(np.float64)
        e += 0.5 * float((b.masses_np * (v * v).sum(axis=1)).sum())
        en = wp.zeros(b.num_springs, dtype=float, device=b.device)
        wp.launch(spring_kernels.spring_energies, dim=b.num_springs, inputs=[b.springs, b.positions, en],
                  device=b.device)
        e += float(en.numpy().astype(np.float64).sum())
        if b.cells is not None:
            ec = wp.zeros(b.num_volume_cells, dtype=float, device=b.device)
            wp.launch(cell_kernels.cell_energies, dim=b.num_volume_cells, inputs=[b.cells, b.positions, ec],
                      device=b.device)
            e += float(ec.numpy().astype(np.float64).sum())
        e -= float((b.masses_np * (b.positions_np() @ gravity)).sum())
    return e


def test_single_spring_follows_backward_euler_and_rests_at_the_analytic_length(device):
    """A mass on a linear damped spring below a fixed point: the step is exactly
    backward Euler of the linear ODE, and the rest length is L0 + m g / k."""
    k, c, m, l0, h = 100.0, 0.5, 0.1, 0.1, 0.01
    body = Body(np.array([[0, 0, 0], [0, 0, -l0]]), np.array([1.0, m]), np.array([[0, 1]]), np.array([l0]),
                np.array([k]), np.array([c]), np.zeros((0, 3), int), fixed=[0], device=device)
    body.velocities.assign(np.array([[0, 0, 0], [0, 0, 0.3]], dtype=np.float32))
    sim = ImplicitSimulator([body], dt=h, gravity=(0, 0, -9.81), tolerance=1e-7)
    # Reference: (M + h c + h^2 k) dv = h (f - h k v) on u = z + l0 (extension -u).
    u, v = 0.0, 0.3
    for _ in range(40):
        sim.substep()
        f = -k * u - c * v - m * 9.81
        dv = h * (f - h * k * v) / (m + h * c + h * h * k)
        v += dv
        u += h * v
        z = body.positions.numpy()[1, 2]
        assert z == pytest.approx(u - l0, abs=2e-6)
    for _ in range(400):
        sim.substep()
    assert body.positions.numpy()[1, 2] == pytest.approx(-l0 - m * 9.81 / k, rel=1e-4)
    assert body.positions.numpy()[0] == pytest.approx([0, 0, 0])
    assert sim.converged and sim.last_iterations <= 2


def _sagging_block(device, material, **kw):
    return slab((0.02, 0.02, 0.02), H, material, fix_bottom=True, device=device, name="block", **kw)


def test_equilibrium_under_gravity_matches_explicit(device):
    """Explicit at a small dt and the quasi-static solve reach the same sag (cubic law)."""
    mat = Material(youngs_modulus=2e3, law="cubic", cubic_coefficient=5.0)
    explicit_body, implicit_body = _sagging_block(device, mat), _sagging_block(device, mat)
    ex = Simulator([explicit_body], dt=1.0, damping=60.0, check_stability=False)
    ex.dt = 0.5 * ex.stability_limit().dt_max  # the step's decay follows dt (the plan is rebuilt)
    ex.step(int(1.0 / ex.dt))
    im = ImplicitSimulator([implicit_body], dt=0.01, tolerance=1e-5)
    out = im.solve_equilibrium(tol=1e-7, max_steps=30)
    assert out["converged"] and out["cg_converged"] and out["steps"] <= 10
    assert out["residual_history_N"][-1] < 1e-3 * out["residual_history_N"][0]
    x_ex, x_im = explicit_body.positions_np(), implicit_body.positions_np()
    sag = np.abs(x_ex - explicit_body.rest_positions.numpy()).max()
    assert sag > 5e-4
    # Measured: the two agree to 1.9e-6 of the 0.956 mm sag, the float32 rounding of the
    # positions (the explicit run's motion has decayed by e^-60); 1e-4 leaves 50x.
    np.testing.assert_allclose(x_im, x_ex, atol=1e-4 * sag)


def test_stable_at_100x_the_explicit_limit(device):
    """No blow-up and no energy growth at dt = 100 x the explicit bound."""
    mat = Material(youngs_modulus=3e3, viscosity=0.5)
    body = _sagging_block(device, mat)
    x = body.rest_positions.numpy()
    rng = np.random.default_rng(1)
    body.positions.assign((x + rng.normal(scale=0.1 * H, size=x.shape) * ~body.fixed_np[:, None]).astype(np.float32))
    probe = ImplicitSimulator([body], dt=1.0, gravity=(0, 0, 0))
    dt = 100.0 * probe.stability_limit().dt_max
    sim = ImplicitSimulator([body], dt=dt, gravity=(0, 0, 0), tolerance=1e-4)
    e = [_energy(sim)]
    for _ in range(60):
        sim.substep()
        e.append(_energy(sim))
        assert sim.converged
    e = np.array(e)
    assert np.all(np.isfinite(body.positions.numpy()))
    assert np.all(np.diff(e) <= 1e-6 * e[0])
    assert e[-1] < 0.05 * e[0]


def _fd_check(sim, p, eps, rtol, what="x"):
    """Central differences of the forces along p against the operator's product."""
    kx, cv = sim.jacobian_products(p)
    bodies = sim.bodies
    arrays = [b.positions if what == "x" else b.velocities for b in bodies]
    base = [a.numpy().astype(np.float64) for a in arrays]
    offs = [b.offset for b in bodies]

    def force_at(sign):
        for a, x0, o in zip(arrays, base, offs):
            a.assign((x0 + sign * eps * p[o:o + len(x0)]).astype(np.float32))
        return sim.global_forces()

    fd = (force_at(1.0) - force_at(-1.0)) / (2.0 * eps)
    for a, x0 in zip(arrays, base):
        a.assign(x0.astype(np.float32))
    got = kx if what == "x" else cv
    scale = np.abs(fd).max()
    assert scale > 0
    np.testing.assert_allclose(got, fd, atol=rtol * scale)


@pytest.mark.parametrize("law", sorted(LAWS))
def test_operator_matches_finite_differences_for_each_law(law, device):
    mat = LAWS[law]
    mat = Material(youngs_modulus=mat.youngs_modulus, law=mat.law, cubic_coefficient=mat.cubic_coefficient,
                   exponential_rate=mat.exponential_rate, knee_strain=mat.knee_strain,
                   knee_stiffness_ratio=mat.knee_stiffness_ratio, viscosity=0.3)
    body = slab((0.02, 0.02, 0.01), H, mat, fix_bottom=False, device=device)
    x = body.rest_positions.numpy().astype(np.float64)
    rng = np.random.default_rng(7)
    n = len(x)
    p = rng.normal(size=(n, 3))
    # Exact Jacobian (psd=False) at a random strained state, with compressed springs.
    body.positions.assign((x * 1.05 + rng.normal(scale=0.06 * H, size=x.shape)).astype(np.float32))
    sim = ImplicitSimulator([body], dt=1e-3, psd=False)
    _fd_check(sim, p, 1e-6, 2e-3)
    _fd_check(sim, p, 0.1, 1e-3, what="v")  # forces are linear in v
    # The clamped operator equals it where every spring is stretched ...
    body.positions.assign((x * 1.15).astype(np.float32))
    sim_psd = ImplicitSimulator([body], dt=1e-3, psd=True)
    _fd_check(sim_psd, p, 1e-6, 2e-3)
    # ... and is symmetric positive semi-definite under compression.
    body.positions.assign((x * 0.9 + rng.normal(scale=0.03 * H, size=x.shape)).astype(np.float32))
    q = rng.normal(size=(n, 3))
    kp, _ = sim_psd.jacobian_products(p)
    kq, _ = sim_psd.jacobian_products(q)
    assert np.sum(q * kp) == pytest.approx(np.sum(p * kq), rel=1e-4)
    assert -np.sum(p * kp) >= 0.0 and -np.sum(q * kq) >= 0.0


@pytest.mark.parametrize("eliminator", ["line", "normal"])
def test_operator_matches_finite_differences_for_contacts(eliminator, device):
    mat = Material(youngs_modulus=3e3)
    a = slab((0.03, 0.03, 0.01), H, mat, fix_bottom=False, device=device, name="a")
    b = slab((0.02, 0.02, 0.01), H, mat, center=(0.0013, 0.0021, 0.0133), fix_bottom=False, device=device, name="b")
    col = Collision(a, b, H, stiffness=50.0, eliminator=eliminator)
    sim = ImplicitSimulator([a, b], [col], dt=1e-3, psd=False)
    col.apply()
    assert col.num_contacts > 0
    rng = np.random.default_rng(3)
    p = rng.normal(size=(sim.num_dofs, 3))
    if eliminator == "normal":
        # the rule holds A's normals and the taper fixed: move B only (every nearest partner is closer
        # than 0.75 r here, where the taper is 1)
        p[: a.num_vertices] = 0.0
    _fd_check(sim, p, 1e-6, 3e-3)
    # The contact blocks are there: the product differs from the springs' alone.
    kx, _ = sim.jacobian_products(p)
    lone = ImplicitSimulator([a, b], [], dt=1e-3, psd=False)
    kx_springs, _ = lone.jacobian_products(p)
    assert np.abs(kx - kx_springs).max() > 0.05 * np.abs(kx).max()


@pytest.mark.parametrize("solver", ["pcg", "warp"])
def test_cg_solves_a_known_spd_system(solver, device):
    body = slab((0.02, 0.02, 0.01), H, Material(youngs_modulus=3e3, viscosity=0.2), fix_bottom=True, device=device)
    body.positions.assign((body.rest_positions.numpy() * 1.1).astype(np.float32))
    sim = ImplicitSimulator([body], dt=0.02, tolerance=1e-6, max_iterations=300, solver=solver, warm_start=False)
    sim.compute_forces(with_springs=False)
    cm, ck, cc = 1.0, 0.02 ** 2, 0.02
    sim.assemble(cm, ck, cc)
    n = sim.num_dofs
    free = sim.mask.numpy() > 0
    # Dense A on the free DOFs from products with unit vectors.
    cols = []
    e = wp.zeros(n, dtype=wp.vec3, device=device)
    y = wp.zeros(n, dtype=wp.vec3, device=device)
    for k in range(3 * n):
        u = np.zeros((n, 3))
        u.flat[k] = 1.0
        e.assign(u.astype(np.float32))
        sim.product(e, y, cm, ck, cc)
        cols.append(y.numpy().astype(np.float64).ravel())
    A = np.array(cols).T
    sel = np.repeat(free, 3)
    Af = A[np.ix_(sel, sel)]
    assert np.allclose(Af, Af.T, atol=1e-6 * np.abs(Af).max())
    assert np.linalg.eigvalsh(0.5 * (Af + Af.T)).min() > 0
    rng = np.random.default_rng(0)
    x_true = np.zeros((n, 3))
    x_true[free] = rng.normal(size=(free.sum(), 3))
    b = (A @ x_true.ravel()).reshape(n, 3)
    sim.b.assign(b.astype(np.float32))
    sim.dv.zero_()
    it, res, ok = sim.pcg.solve(sim.b, sim.dv, cm, ck, cc, warm=False)
    assert ok and res <= 1e-6 and 0 < it <= 300
    x = sim.dv.numpy().astype(np.float64)
    np.testing.assert_allclose(x, x_true, atol=2e-4 * np.abs(x_true).max())
    assert np.all(x[~free] == 0.0)


def test_driven_and_fixed_vertices_are_filtered(device):
    body = slab((0.02, 0.02, 0.02), H, Material(youngs_modulus=3e3), fix_bottom=True, device=device)
    top = body.vertex_sets["top"]
    path = TranslationPath([0.0, 0.1], [[0, 0, 0], [0, 0, -0.004]])
    drv = KinematicDriver(body, top, path)
    sim = ImplicitSimulator([body], [], [drv], dt=0.01, gravity=(0, 0, 0))
    sim.step(5)
    x = body.positions.numpy()
    x0 = body.rest_positions.numpy()
    np.testing.assert_allclose(x[top] - x0[top], np.tile([0, 0, -0.002], (len(top), 1)), atol=1e-6)
    np.testing.assert_allclose(x[body.fixed_np], x0[body.fixed_np], atol=0)
    middle = ~(body.fixed_np | body.driven_np)
    assert np.all(x[middle, 2] - x0[middle, 2] < 0)  # pushed down by the driven top
    assert sim.max_iterations_in_frame >= sim.last_iterations > 0 and sim.converged_in_frame


def test_unconverged_cg_is_flagged_and_logged(device, caplog):
    body = _sagging_block(device, Material(youngs_modulus=3e3))
    sim = ImplicitSimulator([body], dt=0.05, tolerance=1e-9, max_iterations=2)
    with caplog.at_level(logging.WARNING, logger="voxcol.implicit"):
        sim.step(2)
    assert not sim.converged and not sim.converged_in_frame and sim.failures_in_frame == 2
    assert sim.last_iterations == 2 and sim.last_residual > 1e-9
    assert "did not reach" in caplog.text


def test_constructor_checks_and_skips_the_explicit_limit(device):
    body = _sagging_block(device, Material(youngs_modulus=3e3))
    limit = Simulator([body], dt=1e-6).stability_limit().dt_max
    sim = ImplicitSimulator([body], dt=1000 * limit)
    assert sim.stability_limit().dt_max == pytest.approx(limit)
    with pytest.raises(ValueError, match="tolerance"):
        ImplicitSimulator([body], dt=1e-3, tolerance=0.0)
    with pytest.raises(ValueError, match="solver"):
        ImplicitSimulator([body], dt=1e-3, solver="lu")


# -- the cell volume term (poisson_ratio > 1/4) -------------------------------------------
INCOMPRESSIBLE = Material(youngs_modulus=3e3, poisson_ratio=0.45)


def _rotation(x, angle=0.4):
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s],
                                                                          [0.0, s, c]])
    return (x - x.mean(axis=0)) @ r.T + x.mean(axis=0) + 0.003


def test_operator_includes_the_cell_volume_term(device):
    """With poisson_ratio 0.45 the operator's product matches central differences of all
    forces, cell volume forces included: exactly (psd=False) at a random state, and
    with the dropped indefinite part (psd=True) where V = V0 (a rigid rotation) and
    next to it; elsewhere psd=True differs by that part only, and stays symmetric PSD."""
    body = slab((0.02, 0.02, 0.01), H, INCOMPRESSIBLE, fix_bottom=False, device=device)
    assert body.cells is not None and body.num_volume_cells > 0
    x = body.rest_positions.numpy().astype(np.float64)
    rng = np.random.default_rng(11)
    n = len(x)
    p = rng.normal(size=(n, 3))
    # V = V0 in every cell and every spring at rest: the PSD operator is the exact Jacobian.
    xr = _rotation(x)
    body.positions.assign(xr.astype(np.float32))
    sim = ImplicitSimulator([body], dt=1e-3, psd=True)
    assert sim.model.num_cells == body.num_volume_cells
    _fd_check(sim, p, 1e-6, 2e-3)
    # The cells are a large part of it: without their blocks the product is far off.
    kx, _ = sim.jacobian_products(p)
    sim.operator.element_terms.remove(sim.cell_term)  # the operator without the cell volume term
    kx_springs, _ = sim.jacobian_products(p)
    sim.operator.element_terms.append(sim.cell_term)
    assert np.abs(kx - kx_springs).max() > 0.3 * np.abs(kx).max()
    # Next to V = V0 (|V/V0 - 1| ~ 1e-3) the dropped term stays below the tolerance.
    body.positions.assign((xr + rng.normal(scale=2e-4 * H, size=x.shape)).astype(np.float32))
    _fd_check(sim, p, 1e-6, 3e-3)
    # A random strained state: exact with psd=False ...
    body.positions.assign((x * 1.03 + rng.normal(scale=0.05 * H, size=x.shape)).astype(np.float32))
    exact = ImplicitSimulator([body], dt=1e-3, psd=False)
    _fd_check(exact, p, 1e-6, 2e-3)
    # ... and psd=True symmetric positive semi-definite (the dropped part is what differs).
    q = rng.normal(size=(n, 3))
    kp, _ = sim.jacobian_products(p)
    kq, _ = sim.jacobian_products(q)
    assert np.sum(q * kp) == pytest.approx(np.sum(p * kq), rel=1e-4)
    assert -np.sum(p * kp) >= 0.0 and -np.sum(q * kq) >= 0.0
    ke, _ = exact.jacobian_products(p)
    assert 0.0 < np.abs(ke - kp).max() < 0.5 * np.abs(ke).max()


def test_block_diagonal_includes_the_cell_volume_term(device):
    """The preconditioner's 3x3 blocks are the diagonal blocks of cm M + ck K + cc C,
    with (K/V0) g_i g_i^T of every cell (the dropped d2V/dx2 has zero diagonal blocks)."""
    body = slab((0.02, 0.02, 0.01), H, INCOMPRESSIBLE, fix_bottom=False, device=device)
    x = body.rest_positions.numpy().astype(np.float64)
    rng = np.random.default_rng(5)
    body.positions.assign((x * 0.97 + rng.normal(scale=0.05 * H, size=x.shape)).astype(np.float32))
    for psd in (True, False):
        sim = ImplicitSimulator([body], dt=1e-2, psd=psd)
        sim.compute_forces(with_springs=False)
        cm, ck, cc = 1.0, 1e-4, 1e-2
        sim.assemble(cm, ck, cc)
        n = sim.num_dofs
        e = wp.zeros(n, dtype=wp.vec3, device=device)
        y = wp.zeros(n, dtype=wp.vec3, device=device)
        diag = np.zeros((n, 3, 3))
        for k in range(3):
            for i in range(n):
                one = np.zeros((n, 3))
                one[i, k] = 1.0
                e.assign(one.astype(np.float32))
                sim.product(e, y, cm, ck, cc)
                diag[i, :, k] = y.numpy()[i]
        got = sim.pdiag.numpy().astype(np.float64)
        np.testing.assert_allclose(got, diag, rtol=1e-4, atol=1e-5 * np.abs(diag).max())


def test_stable_at_100x_the_explicit_limit_with_volume_term(device):
    """poisson_ratio 0.45 (cell volume stiffness ~3 E): no blow-up, no energy growth."""
    mat = Material(youngs_modulus=3e3, viscosity=0.5, poisson_ratio=0.45)
    body = _sagging_block(device, mat)
    assert body.cells is not None
    x = body.rest_positions.numpy()
    rng = np.random.default_rng(2)
    body.positions.assign((x + rng.normal(scale=0.1 * H, size=x.shape) * ~body.fixed_np[:, None]).astype(np.float32))
    probe = ImplicitSimulator([body], dt=1.0, gravity=(0, 0, 0))
    limit = probe.stability_limit().dt_max
    assert limit < Simulator([_sagging_block(device, Material(youngs_modulus=3e3, viscosity=0.5))], dt=1e-6
                             ).stability_limit().dt_max  # the cells do stiffen it
    sim = ImplicitSimulator([body], dt=100.0 * limit, gravity=(0, 0, 0), tolerance=1e-4)
    e = [_energy(sim)]
    for _ in range(60):
        sim.substep()
        e.append(_energy(sim))
        assert sim.converged
    e = np.array(e)
    assert np.all(np.isfinite(body.positions.numpy()))
    assert np.all(np.diff(e) <= 1e-6 * e[0])
    assert e[-1] < 0.05 * e[0]


def test_operator_matches_finite_differences_for_the_fill_pressure(device):
    """The fill pressure's block (K / V_t) g g^T, g = dV/dx, against central
    differences of the forces, just below the target (p small, so the dropped
    p dg/dx part is negligible), and none above it (no suction)."""
    from voxcol import lattice
    from voxcol.drivers import FillSchedule, InflationDriver

    body = lattice.ellipsoid((0.03, 0.03, 0.02), 0.005, Material(youngs_modulus=2e5, density=1100.0),
                             shell_layers=1, shell_thickness=0.004, device=device)
    v0 = lattice.cavity_volume(body)
    drv = InflationDriver(body, lattice.cavity_triangles(body), FillSchedule([0.0], [v0 * (1 + 1e-4)]),
                          bulk_modulus=2e6)
    sim = ImplicitSimulator([body], drivers=[drv], dt=1e-3, psd=False)
    rng = np.random.default_rng(11)
    x = body.positions_np()
    radial = (x - x.mean(axis=0)) / np.abs(x - x.mean(axis=0)).max()  # changes the volume: g . p large
    for p in (rng.normal(size=(sim.num_dofs, 3)), radial + 0.3 * rng.normal(size=(sim.num_dofs, 3))):
        _fd_check(sim, p, 1e-6, 3e-3)
    lone = ImplicitSimulator([body], dt=1e-3, psd=False)
    kx, _ = sim.jacobian_products(p)
    kx_springs, _ = lone.jacobian_products(p)
    assert np.abs(kx - kx_springs).max() > 0.5 * np.abs(kx).max()  # the rank-one block dominates here
    over = InflationDriver(body, lattice.cavity_triangles(body), FillSchedule([0.0], [0.9 * v0]), bulk_modulus=2e6)
    kx_over, _ = ImplicitSimulator([body], drivers=[over], dt=1e-3, psd=False).jacobian_products(p)
    np.testing.assert_allclose(kx_over, kx_springs, rtol=0, atol=1e-6 * np.abs(kx_springs).max())


def test_wall_metric_is_the_end_state_reaction_and_close_restarts(device):
    """A block resting on a wall under gravity: a quasi-static load step measures the
    wall's force once, at the final state, and it carries the block's weight; a
    dynamic step measures once per step. After close() the threads start again."""
    from voxcol.drivers import PlaneWall

    body = slab((0.02, 0.02, 0.01), H, Material(youngs_modulus=3e3), fix_bottom=False, center=(0, 0, 0.0105),
                device=device)
    wall = PlaneWall(body, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), stiffness=200.0)
    sim = ImplicitSimulator([body], [], [], [wall], dt=2e-3, threads=2)
    info = sim.solve_equilibrium(1e-6, 100)
    assert info["converged"] and wall.samples == 1
    weight = float(body.masses_np.sum()) * 9.81
    assert wall.mean_force()[2] == pytest.approx(weight, rel=1e-3)
    sim.close()
    sim.step(3)
    assert wall.samples == 3 and np.all(np.isfinite(body.positions_np()))
