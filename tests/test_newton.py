"""The energy-based Newton solve (voxcol.implicit.newton).

* the incremental potential's gradient is the step's residual: a central difference
  of inertia + every term's energy + gravity against -b/h from ``kernels.cg.rhs``
  (the per-term checks are in test_terms.py; this covers gravity, inertia and global
  damping, and their sum with the terms);
* the line search never accepts an energy increase: an ascent direction with a
  positive predicted decrease is refused at every trial and the state restored, a
  descent direction is accepted with a lower energy;
* a load step's accepted iterates never raise the energy outside the rounding noise;
* Newton iterations of a time step reduce its equation's net force below the
  tolerance where the linearly implicit step leaves it above.
"""

import numpy as np
import pytest
import warp as wp

from voxcol import Collision, Material
from voxcol.implicit import ImplicitSimulator
from voxcol.implicit import newton as newton_module
from voxcol.implicit import quasi_static
from voxcol.lattice import slab

H = 0.004


def _pressed(device, **kw):
    """A soft slab (fixed bottom) and a stiffer block resting on it in contact, under
    gravity, perturbed: every piece of the potential is loaded."""
    soft = Material(youngs_modulus=3e3, poisson_ratio=0.45, law="cubic", cubic_coefficient=10.0)
    base = slab((0.024, 0.024, 0.012), H, [(0.012, soft)], fix_bottom=True, name="base", device=device)
    top = slab((0.012, 0.012, 0.008), H, [(0.008, Material(youngs_modulus=2e4))], fix_bottom=False,
               center=(0.0, 0.0, 0.0115), name="top", device=device)
    rng = np.random.default_rng(5)
    for body in (base, top):
        x = body.rest_positions.numpy().astype(np.float64)
        free = ~body.fixed_np[:, None]
        body.positions.assign((x + rng.normal(scale=0.05 * H, size=x.shape) * free).astype(np.float32))
    col = Collision(top, base, 0.0045, stiffness=50.0, eliminator="line", check_radius=False)
    return ImplicitSimulator([base, top], [col], dt=0.01, gravity=(0.0, 0.0, -9.81), **kw)


def test_incremental_potential_gradient_is_the_step_residual(device):
    """d/dx [inertia + U - g^T M x] = -b / h with b = h (f + m g - beta m v) - m (v - v0)
    on the free vertices, v = (x - x0)/h: the step's equation is the potential's
    stationarity (gravity, inertia and global damping included)."""
    sim = _pressed(device, damping=5.0)
    h, beta = sim.dt, sim.damping
    nb = sim._newton_buffers()
    m = sim.model
    x0 = m.positions.numpy().astype(np.float64)
    rng = np.random.default_rng(2)
    free = (m.inv_masses.numpy() > 0)[:, None]
    v0 = rng.normal(scale=0.02, size=x0.shape) * free
    nb["x0"].assign(x0.astype(np.float32))
    nb["v0"].assign(v0.astype(np.float32))
    sim.operator.update_mask()
    # an iterate away from x0: inertia's gradient is loaded too
    x = x0 + rng.normal(scale=0.02 * H, size=x0.shape) * free

    def state(xs):
        m.positions.assign(xs.astype(np.float32))
        m.velocities.assign(((xs - x0) / h).astype(np.float32))

    state(x)
    residual = sim.newton_residual(h, beta, inertia=True)
    b = nb["r"].numpy().astype(np.float64) * free
    assert residual > 0.0 and np.abs(b).max() > 0.0
    p = rng.normal(size=x0.shape) * free
    p /= np.abs(p).max()
    eps = 2e-6  # [m]: no contact switches over +-eps; float32 positions round to ~1e-9 m
    merits = []
    for s in (eps, -eps):
        state(x + s * p)
        u, _ = sim.potential()
        merits.append(u + sim.inertia_potential(h, beta))
    slope = (merits[0] - merits[1]) / (2 * eps)
    want = -float(np.sum(b * p)) / h
    # Measured |slope - want| / |want| = 1.1e-4 (float32 energies over a 4e-6 m step, as
    # in test_terms.py); 3e-3 as there.
    assert slope == pytest.approx(want, rel=3e-3)


def test_inertia_potential_matches_numpy(device):
    """The inertia part of the incremental potential (one kernel pass, float64 sum)
    against numpy in float64 over the free vertices: (1 + h beta)/(2 h^2) sum m |dx|^2
    - (1/h) sum m v0 . dx, dx = x - x0. A fixed vertex moved far must add nothing."""
    sim = _pressed(device, damping=5.0)
    h, beta = sim.dt, sim.damping
    nb = sim._newton_buffers()
    m = sim.model
    sim.operator.update_mask()
    rng = np.random.default_rng(7)
    x0 = m.positions.numpy().astype(np.float64)
    v0 = rng.normal(scale=0.02, size=x0.shape)
    x = x0 + rng.normal(scale=0.3 * H, size=x0.shape)
    free = m.inv_masses.numpy() > 0
    assert free.sum() > 0 and (~free).sum() > 0
    x[~free] += 1.0  # a constrained vertex 1 m away: outside the potential
    nb["x0"].assign(x0.astype(np.float32))
    nb["v0"].assign(v0.astype(np.float32))
    m.positions.assign(x.astype(np.float32))
    # the same float32 inputs as the kernel sees
    x32, x032, v032 = (a.astype(np.float32).astype(np.float64) for a in (x, x0, v0))
    mass = m.masses.numpy().astype(np.float64)[free]
    dx = (x32 - x032)[free]
    want = ((1.0 + h * beta) / (2.0 * h * h) * np.dot(mass, np.einsum("ij,ij->i", dx, dx))
            - np.dot(mass, np.einsum("ij,ij->i", v032[free], dx)) / h)
    got = sim.inertia_potential(h, beta)
    assert abs(want) > 0.0
    # float64 throughout: the two sums differ only in their order (measured 1e-16 relative)
    assert got == pytest.approx(want, rel=1e-12)


def _direction(sim):
    """The quasi-static Newton direction at the current state: (pred, phi0)."""
    h = 1.0
    sim._newton_buffers()
    sim._nb["v0"].zero_()
    sim.save_iterate()
    sim.implicit_step(h, quasi_static=True, integrate=False)
    sim.descent_direction(sim.b)
    sim.cap_step(h)
    return sim._free_dot(sim.b, sim.dv), sim.potential()[0]


def test_the_line_search_never_accepts_an_energy_increase(device):
    """Along -dv (an ascent direction) with the descent's positive predicted decrease,
    every trial raises the energy: nothing is accepted and the state is restored.
    Along dv the first trial lowers it and is kept. A search that accepted a trial
    without comparing energies (or a force-norm test, as the old backtracking)
    fails the first half."""
    sim = _pressed(device)
    pred, phi0 = _direction(sim)
    assert pred > 0.0
    start = sim.model.positions.numpy().copy()
    wp.launch(newton_module.cgk.scale_vectors, dim=sim.num_dofs, inputs=[sim.dv, -1.0], device=sim.device)
    seen = []

    def merit(alpha):
        phi, scale = sim.potential()
        seen.append(phi)
        return phi, scale

    slope = lambda: sim.line_slope(1.0, 0.0, inertia=False)  # noqa: E731  (the noise fallback, too)
    out = sim.line_search(merit, phi0, pred, 1.0, move_velocity=False, slope=slope)
    assert not out.accepted and out.alpha == 0.0 and out.trials == newton_module.MAX_HALVINGS + 1
    assert min(seen) > phi0  # every trial was an increase (the control: the test's premise holds)
    np.testing.assert_array_equal(sim.model.positions.numpy(), start)
    wp.launch(newton_module.cgk.scale_vectors, dim=sim.num_dofs, inputs=[sim.dv, -1.0], device=sim.device)
    out = sim.line_search(merit, phi0, pred, 1.0, move_velocity=False, slope=slope)
    assert out.accepted and not out.by_slope and out.merit < phi0 - newton_module.ARMIJO * out.alpha * pred


def test_a_load_step_lowers_the_energy_at_every_accepted_iterate(device, monkeypatch):
    """The load step's accepted iterates: Phi never rises outside the rounding noise
    (within it, only on a still descending slope), and the step converges."""
    sim = _pressed(device)
    log = []
    original = sim.line_search

    def recording(merit, phi0, pred, h, **kw):
        out = original(merit, phi0, pred, h, **kw)
        log.append((phi0, out))
        return out

    monkeypatch.setattr(sim, "line_search", recording)
    info = sim.solve_equilibrium(1e-5, 40)
    assert info["converged"] and not info["stalled"] and len(log) >= 2
    for phi0, out in log:
        assert out.accepted
        if not out.by_slope:
            assert out.merit < phi0
    assert info["residual_history_N"][-1] < 1e-5


def test_a_stalled_load_step_is_reported(device, monkeypatch):
    """A line search that finds no lower energy ends the load step: not converged,
    ``stalled``, and the state is the last accepted one."""
    sim = _pressed(device)
    start = sim.model.positions.numpy().copy()
    monkeypatch.setattr(sim, "line_search", lambda *a, **k: newton_module.LineSearchResult(False, 0.0, 0.0, 11, False))
    info = sim.solve_equilibrium(1e-6, 10)
    assert info["stalled"] and not info["converged"] and info["steps"] == 1
    np.testing.assert_array_equal(sim.model.positions.numpy(), start)


def test_newton_iterations_settle_the_time_step(device):
    """With newton_iterations > 1 a time step ends with its equation's net force below
    newton_tolerance; the linearly implicit step (one iteration) leaves more."""
    tol = 1e-4  # [N]
    lin, newt = _pressed(device), _pressed(device, newton_iterations=8, newton_tolerance=tol)
    lin.substep()
    newt.substep()
    # the residual of the step just taken, from the step's own start: rebuild it
    one = _pressed(device, newton_iterations=8, newton_tolerance=tol)
    h = one.dt
    nb = one._newton_buffers()
    wp.copy(nb["x0"], one.model.positions)
    wp.copy(nb["v0"], one.model.velocities)
    x_lin, x_newt = lin.model.positions.numpy(), newt.model.positions.numpy()
    residuals = []
    for x in (x_lin, x_newt):
        one.model.positions.assign(x)
        one.model.velocities.assign(((x.astype(np.float64) - nb["x0"].numpy()) / h).astype(np.float32))
        residuals.append(one.newton_residual(h, 0.0, inertia=True))
    assert newt.newton_max_in_frame >= 2 and newt.stalls_in_frame == 0
    assert residuals[1] <= tol < residuals[0]


def _slack_fill(device):
    """A free shell whose fill's target is below its cavity: the fill is slack."""
    from voxcol import lattice
    from voxcol.drivers import FillSchedule, InflationDriver

    body = lattice.ellipsoid((0.04, 0.04, 0.02), 0.005, Material(youngs_modulus=2e5, density=1100.0),
                             shell_layers=1, shell_thickness=0.004, device=device, name="expander")
    target = 0.99 * lattice.cavity_volume(body)
    fill = InflationDriver(body, lattice.cavity_triangles(body), FillSchedule([0.0], [target]), bulk_modulus=2e6)
    sim = ImplicitSimulator([body], drivers=[fill], dt=0.01, gravity=(0.0, 0.0, 0.0))
    return sim, fill, target


def test_a_slack_fill_takes_its_pushing_stiffness_only_when_asked(device):
    """The fill's Jacobian above its target is 0 (the energy's curvature there); with
    ``slack_stiffness`` it is K / V_t g g^T (g = dV/dx, numpy from the triangles):
    the operator's product against the one without the flag."""
    from voxcol.body import signed_volume

    sim, fill, target = _slack_fill(device)
    body, op = fill.body, sim.operator
    sim.compute_forces()
    rng = np.random.default_rng(3)
    p = rng.normal(size=(sim.num_dofs, 3))
    products = []
    for flag in (False, True):
        fill.slack_stiffness = flag
        op.assemble(0.0, 1.0, 0.0)
        y = wp.zeros(sim.num_dofs, dtype=wp.vec3, device=device)
        op.product(wp.array(p.astype(np.float32), dtype=wp.vec3, device=device), y, 0.0, 1.0, 0.0)
        products.append(y.numpy().astype(np.float64))
    x = body.positions.numpy().astype(np.float64)
    tris = fill.triangles.numpy()
    g = np.zeros_like(x)
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    np.add.at(g, tris[:, 0], np.cross(b, c) / 6.0)
    np.add.at(g, tris[:, 1], np.cross(c, a) / 6.0)
    np.add.at(g, tris[:, 2], np.cross(a, b) / 6.0)
    assert signed_volume(x, tris) > target  # the premise: slack
    want = 2e6 / target * g * np.sum(g * p)
    diff = products[1] - products[0]
    # float32 products of the rank-one term against float64: 1e-4 of its largest entry
    # (the difference of two float32 products, each rounding the springs' part too).
    np.testing.assert_allclose(diff, want, rtol=0, atol=1e-4 * np.abs(want).max())
    assert np.abs(want).max() > 0.0


def test_a_stall_at_a_slack_fill_is_retried_with_its_stiff_side(device, monkeypatch):
    """A stalled line search with a slack fill stiffens it and retries the same
    iterate; a second stall ends the load step as stalled; the flag is cleared after."""
    sim, fill, _ = _slack_fill(device)
    seen = []

    def failing(*a, **k):
        seen.append(fill.slack_stiffness)
        return newton_module.LineSearchResult(False, 0.0, 0.0, 11, False)

    monkeypatch.setattr(sim, "line_search", failing)
    start = sim.model.positions.numpy().copy()
    sim.model.positions.assign((start * 1.02).astype(np.float32))  # off equilibrium: forces to solve
    info = sim.solve_equilibrium(1e-9, 10)
    assert seen == [False, True]
    assert info["stalled"] and info["stiffened_fill"] and info["steps"] == 2
    assert fill.slack_stiffness is False


def _stiff_on_soft(device):
    """A stiff block (2e5 Pa, 12 mm) on a soft layer (300 Pa, 4 mm) with a fixed bottom,
    under gravity tilted 0.3 m/s^2 sideways: the block shearing the layer is a soft mode,
    a small net force on each vertex for a large move of the block (as the expander
    sliding in its soft pocket)."""
    stiff = Material(youngs_modulus=2e5, poisson_ratio=0.3)
    soft = Material(youngs_modulus=300.0, poisson_ratio=0.3)
    body = slab((0.016, 0.016, 0.016), H, [(0.004, soft), (0.012, stiff)], fix_bottom=True, name="column",
                device=device)
    return ImplicitSimulator([body], dt=0.01, gravity=(0.3, 0.0, -9.81))


def test_a_soft_mode_is_settled_only_when_its_newton_step_is_small(device):
    """The step test: with step_tol a load step that meets the force test while its
    Newton step is large is not converged (max_steps=1: the force test passes, the step
    does not) and goes on until the step is small; its state is then near the
    equilibrium. The positive control, the force test alone, declares the same load
    step converged after one iteration with a large step, farther from it. The
    reference equilibrium: the same solve continued to the float32 noise floor of the
    net force (measured 1.1e-6 N), its step 1e-9 m."""
    tol, step_tol = 1e-4, 1e-6  # [N], [m]
    ref = _stiff_on_soft(device)
    out = ref.solve_equilibrium(5e-6, 100, step_tol=1e-8)
    assert out["converged"] and out["residual_N"] <= 5e-6
    x_ref = ref.model.positions.numpy().astype(np.float64)

    force_only = _stiff_on_soft(device)
    early = force_only.solve_equilibrium(tol, 50)
    # Measured: 1 iteration, net force 9.5e-5 N, its step 3.5e-4 m, 1.9e-5 m off the reference.
    assert early["converged"] and early["residual_N"] <= tol and early["steps"] == 1
    assert early["step_m"] > 100 * step_tol
    err_early = np.abs(force_only.model.positions.numpy() - x_ref).max()

    one = _stiff_on_soft(device)
    held = one.solve_equilibrium(tol, 1, step_tol=step_tol)
    assert held["residual_N"] <= tol and held["step_m"] > step_tol
    assert not held["converged"] and not held["stalled"]  # the force test alone would pass

    both = _stiff_on_soft(device)
    settled = both.solve_equilibrium(tol, 50, step_tol=step_tol)
    # Measured: 4 iterations, steps 3.5e-4, 2e-5, 1.7e-6, 2e-7 m; 2.8e-8 m off the reference.
    assert settled["converged"] and settled["steps"] > early["steps"]
    assert settled["step_m"] <= step_tol and settled["residual_N"] <= tol
    assert settled["step_history_m"][0] == pytest.approx(early["step_m"], rel=1e-6)  # the same first direction
    err = np.abs(both.model.positions.numpy() - x_ref).max()
    # A converged Newton step bounds the distance to the minimum: within 10x the step
    # tolerance (measured 2.8e-8 m), where the force test alone left 1.9e-5 m.
    assert err <= 10 * step_tol < err_early


def test_the_step_test_measures_the_whole_step_not_the_accepted_move(device, monkeypatch):
    """A line search that keeps 1/1024 of the direction moves the vertices less than the
    step tolerance; the step reported is the whole direction's, so the load step is
    not settled by a short accepted move."""
    sim = _pressed(device)
    original = sim.line_search

    def short(merit, phi0, pred, h, **kw):
        wp.launch(newton_module.cgk.scale_vectors, dim=sim.num_dofs, inputs=[sim.dv, 1.0 / 1024.0], device=sim.device)
        return original(merit, phi0, pred / 1024.0, h, **kw)

    monkeypatch.setattr(sim, "line_search", short)
    before = sim.model.positions.numpy().astype(np.float64)
    info = sim.solve_equilibrium(1.0, 1, step_tol=1e-6)  # the force test (1 N) passes at once
    moved = np.linalg.norm(sim.model.positions.numpy() - before, axis=1).max()
    # Measured: a 6.4e-4 m step, 6.2e-7 m moved: the move alone would pass the test.
    assert info["steps"] == 1 and 0.0 < moved < 1e-6 < info["step_m"]
    assert not info["converged"]



def _load_steps(sim, times, tol, nudge_before=None):
    """Load steps at ``times`` [s] under gravity growing linearly in time (g t / 10,
    where the slab's response is linear within 1 %): the load the predictor
    extrapolates. nudge_before: a time before whose load step one free vertex is moved
    1 um (a caller moving the bodies between load steps)."""
    infos = []
    for t in times:
        if t == nudge_before:
            x = sim.model.positions.numpy()
            free = np.flatnonzero(sim.operator.mask.numpy() > 0)
            x[free[0], 0] += 1e-6
            sim.model.positions.assign(x)
        sim.gravity = (0.0, 0.0, -0.981 * t)
        infos.append(sim.solve_equilibrium(tol, 60, time=float(t)))
    return infos


def test_a_load_step_starts_from_the_last_two_extrapolated(device):
    """The predictor: at the third load step of a load growing linearly in time, the free
    vertices first move along the last load step's displacement; the move is kept (the
    Armijo test on the energy at the new load) and, the response being near linear,
    lands within the two kept ends' tolerance of the new equilibrium; the load step
    settles where one without it does. Not with fewer than two load steps behind, nor
    after the bodies were moved (the guard compares the state with the last load
    step's end bit for bit)."""
    tol = 1e-6  # [N]

    def soft_slab():
        body = slab((0.024, 0.024, 0.012), H, [(0.012, Material(youngs_modulus=3e3, poisson_ratio=0.45))],
                    fix_bottom=True, name="base", device=device)
        return ImplicitSimulator([body], [], dt=0.01)

    sim, ref = soft_slab(), soft_slab()
    ahead = _load_steps(sim, (1, 2, 3), tol)
    nudged = _load_steps(ref, (1, 2, 3), tol, nudge_before=3)
    assert all(i["converged"] for i in ahead + nudged)
    assert [i["predicted"] for i in ahead] == [False, False, True]
    assert [i["predicted"] for i in nudged] == [False, False, False]
    start, predicted = ahead[2]["residual_history_N"][:2]
    # measured: 6.3e-5 N at the load step's start, 5.6e-7 N after the predictor (no Newton
    # iteration left to do); exact for a linear response but for the kept ends' own net
    # force (up to tol each, 2 x_2 - x_1: 3 tol), the springs' rotation adds little here
    assert predicted <= 3.0 * tol < start
    assert ahead[2]["steps"] == 0
    # the control: Newton's first iterate from the same start leaves 7.4e-6 N
    assert nudged[2]["residual_history_N"][1] > 3.0 * tol
    x, y = sim.model.positions.numpy(), ref.model.positions.numpy()
    moved = np.abs(x - soft_slab().model.positions.numpy()).max()
    # both within 1e-6 N of the same equilibrium: measured 3.6e-8 m apart, the load steps
    # having moved vertices 5.4e-5 m
    assert np.abs(x - y).max() < 1e-6 < 1e-5 < moved


def test_spring_energy_split_over_threads_is_the_one_launch_sum_bit_for_bit():
    """The implicit simulator splits the springs' energies over its threads
    (``SpringTerm.energy_pool``): the sum is the single launch's bit for bit, and a
    1e-6 m move of one vertex changes it (the comparison can fail)."""
    sim = _pressed("cpu", threads=2)
    term = sim.spring_term
    assert term.energy_pool is not None
    split = term.energy()
    pool, term.energy_pool = term.energy_pool, None
    single = term.energy()
    assert split == single and split > 0.0
    x = sim.model.positions.numpy().copy()
    x[-1, 2] += 1e-6
    sim.model.positions.assign(x)
    moved = term.energy()
    term.energy_pool = pool
    assert term.energy() == moved != single
    sim.close()


# -- the slow mode's extended line (``QuasiStatic._extend_line``) ---------------------------


def _newton_line(device, shrink):
    """The pressed slab and block (``_pressed``), one quasi-static Newton direction at the
    perturbed state, scaled by ``shrink`` (a model ``1/shrink`` times too stiff along it),
    and the state moved to alpha = 1 on it: (sim, pred, phi at alpha = 1, the potential's
    scale)."""
    sim = _pressed(device)
    pred, _ = _direction(sim)
    wp.launch(newton_module.cgk.scale_vectors, dim=sim.num_dofs, inputs=[sim.dv, shrink], device=sim.device)
    sim.place_on_line(1.0, 1.0)
    phi, scale = sim.potential()
    return sim, pred * shrink, phi, scale


def test_a_line_whose_minimum_lies_far_beyond_alpha_one_is_extended(device):
    """A direction an eighth of the Newton step (the minimum along it near alpha = 8):
    alpha doubles while the slope stays above half its start, to 4 for the quadratic
    (slope pred (1 - alpha / 8), half of pred at 4); measured 8, the cubic law's slope at
    4 being 0.525 of its start (0.054 at 8), each doubling lowering the potential."""
    sim, pred, phi1, scale = _newton_line(device, 0.125)
    alpha, phi = sim._extend_line(1.0, pred, phi1, max_alpha=64.0)
    print(f"alpha {alpha}, potential {phi1:.9e} -> {phi:.9e} J (scale {scale:.3e})")
    assert alpha in (4.0, 8.0)  # 4 for the quadratic; the energy's cubic parts may take it one further
    assert phi < phi1 - newton_module.ENERGY_NOISE * scale  # a real decrease, not within the noise
    assert sim.potential()[0] == phi  # the state left is the point returned


def test_a_line_at_its_newton_step_and_the_step_limit_are_not_extended(device):
    """The control: the whole Newton direction (minimum near alpha = 1) stays at 1, bit
    for bit where alpha = 1 put it; and with room for no doubling (max_alpha < 2) nothing
    is evaluated."""
    sim, pred, phi1, _ = _newton_line(device, 1.0)
    at_one = sim.model.positions.numpy().copy()
    alpha, phi = sim._extend_line(1.0, pred, phi1, max_alpha=64.0)
    assert alpha == 1.0 and phi == phi1
    np.testing.assert_array_equal(sim.model.positions.numpy(), at_one)
    sim, pred, phi1, _ = _newton_line(device, 0.125)
    at_one = sim.model.positions.numpy().copy()
    assert sim._extend_line(1.0, pred, phi1, max_alpha=1.9) == (1.0, phi1)
    np.testing.assert_array_equal(sim.model.positions.numpy(), at_one)


def test_a_doubling_past_the_lines_minimum_is_refused_and_the_state_left_at_the_last_kept(device, monkeypatch):
    """With the slope test at 0 (double while the potential still descends), the eighth
    of the Newton step doubles to alpha = 8 (slope there measured 0.054 of its start)
    and on to 16, past the minimum (slope -0.74 of its start, potential 3.8e-4 J above
    alpha = 8's at a scale of 7.8e-4 J): that doubling is refused, and the state left is
    alpha = 8's, bit for bit where the line point puts it, its potential the one returned."""
    monkeypatch.setattr(quasi_static, "EXTEND_SLOPE", 0.0)
    sim, pred, phi1, _ = _newton_line(device, 0.125)
    alpha, phi = sim._extend_line(1.0, pred, phi1, max_alpha=64.0)
    assert alpha == 8.0
    left = sim.model.positions.numpy().copy()
    sim.place_on_line(8.0, 1.0)
    np.testing.assert_array_equal(left, sim.model.positions.numpy())
    assert sim.potential()[0] == phi


def test_a_load_steps_extended_lines_stay_within_the_step_limit(device, monkeypatch):
    """The wiring of ``_extend_line`` in a load step (the pressed slab and block from
    rest, measured: 7 Newton iterates, two stagnating ones whose next lines are offered an
    extension, with room for alpha up to 5.2 and 29.6): each offer's max_alpha times the
    largest free move at alpha = 1 (measured here from the positions, not the solver's
    figure) is within the step limit, and the point left is within it of the line's
    start. A max_alpha that ignored the step limit (64) fails the first; a load step that
    never offered one fails the count."""
    sim = _pressed(device)
    offers = []
    original = sim._extend_line
    nb = sim._newton_buffers()

    def free_move():
        free = sim.operator.mask.numpy() > 0.0
        return float(np.linalg.norm((sim.model.positions.numpy() - nb["x"].numpy())[free], axis=1).max())

    def spy(h, pred, phi, max_alpha):
        at_one = free_move()
        out = original(h, pred, phi, max_alpha)
        offers.append((max_alpha, at_one, free_move()))
        return out

    monkeypatch.setattr(sim, "_extend_line", spy)
    info = sim.solve_equilibrium(1e-6, 60)
    limit = sim.step_limit()
    print(f"offers (max_alpha, move at 1, move left) {offers}, step limit {limit}")
    assert info["converged"] and offers
    for max_alpha, at_one, left in offers:
        # float32 positions: the moves measured carry ~1e-7 relative rounding
        assert max_alpha * at_one <= limit * (1.0 + 1e-5)
        assert left <= limit * (1.0 + 1e-5)
