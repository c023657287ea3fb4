"""The implicit solver's multigrid preconditioner (``voxcol/implicit/multigrid.py``,
``kernels/multigrid.py``): trilinear prolongation against linear fields, the fine
matrix against the matrix-free product, the V-cycle symmetric positive definite, and
CG with it against numpy's dense solve and against block Jacobi."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from voxcol.implicit import ImplicitSimulator
from voxcol.implicit.multigrid import Multigrid, trilinear_prolongation
from voxcol.scene import load_scene

SCENE = (Path(__file__).parent / "data" / "mini.toml").read_text().replace(
    "viscosity = 0.05\n", "viscosity = 0.05\npoisson_ratio = 0.45\n")


def _in_contact(tmp_path, device="cpu", spacing=0.005):
    p = tmp_path / "mini.toml"
    p.write_text(SCENE)
    world = load_scene(p, ["simulation.integrator=implicit", "simulation.substeps=5",
                           f"simulation.device={device}", f"bodies.block.spacing={spacing}"]).build()
    for _ in range(12):  # the pusher presses into the block
        world.simulator.step(5)
    assert world.collisions["touch"].num_contacts > 0
    return world.simulator


def _multigrid(sim, h=None, **kw) -> ImplicitSimulator:
    """A simulator on the same bodies and contacts with the V-cycle, levels down to
    30 unknowns (the mini scene would otherwise fit one dense level)."""
    mg = ImplicitSimulator(sim.bodies, sim.collisions, sim.drivers, dt=sim.dt, preconditioner="multigrid",
                           multigrid_coarse_unknowns=30, **kw)
    h = mg.dt if h is None else h
    mg.compute_forces(with_springs=False)
    mg.assemble(1.0, h * h, h)
    return mg


def test_trilinear_prolongation_reproduces_linear_fields():
    """Rigid motions and uniform strains are in the coarse space exactly: P applied to
    a linear field's nodal values gives the field at the points; a point on a node
    takes that node alone."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.02, 0.03, size=(500, 3))
    lattice = np.stack(np.meshgrid(*[np.arange(5) * 0.0025] * 3, indexing="ij"), -1).reshape(-1, 3)
    lattice = lattice.astype(np.float32).astype(np.float64) - 0.05  # float32 rest positions, off the grid by ~1e-9 m
    # exact for general points; on the lattice within the snapping of its float32
    # positions to the grid (measured 4.7e-10 m for offsets of ~1e-9 m)
    for x, origin, atol in ((points, points.min(axis=0), 1e-12), (lattice, lattice.min(axis=0), 1e-8)):
        rows, cols, w, nodes = trilinear_prolongation(x, 0.005, origin)
        field = np.array([[0.3, -1.2, 0.5], [2.0, 0.1, -0.7], [-0.4, 0.9, 1.1]])
        u_nodes = nodes @ field.T + 0.01
        u = np.zeros_like(x)
        np.add.at(u, rows, w[:, None] * u_nodes[cols])
        np.testing.assert_allclose(u, x @ field.T + 0.01, rtol=0, atol=atol)
    counts = np.bincount(rows, minlength=len(lattice)).reshape(5, 5, 5)
    assert counts[0, 0, 0] == 1 and counts[1, 0, 0] == 2 and counts[1, 1, 1] == 8  # on a node, edge, cell centre


def test_fine_matrix_is_the_operator(tmp_path):
    """The levels' fine matrix, built from triplets, against the matrix-free product on
    random vectors (free block: S A S; constrained rows the identity)."""
    mg = _multigrid(_in_contact(tmp_path))
    level = mg.operator.coarse_level
    assert isinstance(level, Multigrid) and len(level.levels) >= 3 and mg.num_slots > 0
    a = Multigrid._dense(level.levels[0].a)
    free = np.repeat(mg.mask.numpy() > 0, 3)
    rng = np.random.default_rng(1)
    y = wp.zeros(mg.num_dofs, dtype=wp.vec3)
    for _ in range(3):
        x = rng.normal(size=3 * mg.num_dofs) * free
        mg.product(wp.array(x.reshape(-1, 3).astype(np.float32), dtype=wp.vec3), y, 1.0, mg.dt ** 2, mg.dt)
        ref = y.numpy().reshape(-1).astype(np.float64) * free
        # float32 blocks summed in another order: measured 3e-7 of the largest entry
        np.testing.assert_allclose((a @ x) * free, ref, rtol=0, atol=1e-5 * np.abs(ref).max())


def test_coarse_matrices_are_galerkin_products(tmp_path):
    """Each level's matrix is R A P of the one above (level 1 through the elastic map
    plus the contacts' product, the others by warp.sparse), against numpy."""
    mg = _multigrid(_in_contact(tmp_path))
    levels = mg.operator.coarse_level.levels
    for fine, coarse in zip(levels[:-1], levels[1:]):
        a, p = Multigrid._dense(fine.a), Multigrid._dense_rect(fine.p)
        ref = p.T @ a @ p
        # float32 sums in another order: measured 1e-7 of the largest entry
        np.testing.assert_allclose(Multigrid._dense(coarse.a), ref, rtol=0, atol=1e-5 * np.abs(ref).max())


def test_vcycle_is_symmetric_positive_definite(tmp_path, device):
    """x . V y = y . V x and V positive definite on the free unknowns (CG needs both),
    checked on the dense V built column by column."""
    mg = _multigrid(_in_contact(tmp_path, device))
    level = mg.operator.coarse_level
    free = np.flatnonzero(np.repeat(mg.mask.numpy() > 0, 3))
    r = wp.zeros(mg.num_dofs, dtype=wp.vec3, device=mg.device)
    z = wp.zeros_like(r)
    v = np.zeros((len(free), len(free)))
    for k, dof in enumerate(free):
        e = np.zeros(3 * mg.num_dofs, np.float32)
        e[dof] = 1.0
        r.assign(e.reshape(-1, 3))
        level.apply(r, z)
        v[:, k] = z.numpy().reshape(-1)[free]
    scale = np.abs(v).max()
    # float32 cycle: asymmetry measured at 2e-7 of the largest entry
    np.testing.assert_allclose(v, v.T, rtol=0, atol=1e-5 * scale)
    eig = np.linalg.eigvalsh(0.5 * (v + v.T))
    assert eig.min() > 1e-4 * eig.max(), (eig.min(), eig.max())
    # constrained unknowns get nothing
    r.assign(np.random.default_rng(2).normal(size=(mg.num_dofs, 3)).astype(np.float32)
             * mg.mask.numpy()[:, None].astype(np.float32))
    level.apply(r, z)
    assert np.all(z.numpy()[mg.mask.numpy() == 0] == 0.0)


@pytest.mark.parametrize("sweeps", [1, 2])
def test_cg_with_multigrid_solves_the_step_in_fewer_iterations(tmp_path, sweeps):
    """A load step's system in contact, solved to 1e-6 with the V-cycle, equals numpy's
    dense solve, in fewer iterations than block Jacobi and the two-level method (on
    the block at half the mini scene's spacing, 845 vertices)."""
    sim = _in_contact(tmp_path, spacing=0.0025)
    runs = {}
    for name in ("jacobi", "two_level", "multigrid"):
        kw = {"multigrid_sweeps": sweeps} if name == "multigrid" else {}
        s = (_multigrid(sim, 1.0, tolerance=1e-6, max_iterations=2000, **kw) if name == "multigrid" else
             ImplicitSimulator(sim.bodies, sim.collisions, sim.drivers, dt=sim.dt, preconditioner=name,
                               tolerance=1e-6, max_iterations=2000, coarse=2))
        h = 1.0  # a load step's (equilibrium_step): stiffness-dominated, where block Jacobi is slow
        s.compute_forces(with_springs=False)
        s.assemble(1.0 + h * s.damping, h * h, h)
        rng = np.random.default_rng(4)
        b_np = rng.normal(size=(s.num_dofs, 3)).astype(np.float32) * s.mask.numpy()[:, None]
        b = wp.array(b_np, dtype=wp.vec3)
        dv = wp.zeros_like(b)
        it, res, ok = s.pcg.solve(b, dv, 1.0 + h * s.damping, h * h, h, warm=False)
        assert ok, (name, it, res)
        runs[name] = (it, dv.numpy().reshape(-1).astype(np.float64))
        if name == "multigrid":
            a = Multigrid._dense(s.operator.coarse_level.levels[0].a)
            free = np.flatnonzero(np.repeat(s.mask.numpy() > 0, 3))
            ref = np.zeros(3 * s.num_dofs)
            ref[free] = np.linalg.solve(a[np.ix_(free, free)], b_np.reshape(-1)[free].astype(np.float64))
            # relative residual 1e-6, float32 products: measured 2e-6 of the largest component
            np.testing.assert_allclose(runs[name][1], ref, rtol=0, atol=1e-4 * np.abs(ref).max())
    it = {name: run[0] for name, run in runs.items()}
    assert it["multigrid"] < 0.5 * it["jacobi"] and it["multigrid"] < it["two_level"], it


def test_preconditioner_key_is_checked(tmp_path):
    p = tmp_path / "mini.toml"
    p.write_text(SCENE)
    from voxcol.scene import SceneError

    with pytest.raises(SceneError, match="preconditioner"):
        load_scene(p, ["simulation.integrator=implicit", "simulation.preconditioner=amg"])
    sim = load_scene(p, ["simulation.integrator=implicit", "simulation.preconditioner=jacobi"]).build().simulator
    assert sim.operator.coarse_level is None
    with pytest.raises(ValueError, match="needs solver 'pcg'"):
        ImplicitSimulator(sim.bodies, sim.collisions, sim.drivers, dt=sim.dt, preconditioner="multigrid",
                          solver="warp")


def test_coarsest_inverse_takes_rank_one_terms_by_sherman_morrison(tmp_path):
    """The coarsest level's inverse with a rank-one term k u u^T added (the fill's,
    here a stand-in with k 1e4 times the matrix's scale, as K/V_t is against the
    tissue) against numpy's inverse of the dense sum."""
    from voxcol.terms import RankOne

    mg = _multigrid(_in_contact(tmp_path))
    level = mg.operator.coarse_level
    a = Multigrid._dense(level.levels[-1].a)
    u = np.random.default_rng(4).normal(size=a.shape[0])
    k = 1e4 * np.abs(a).max() / float(u @ u)

    class Stiff:
        def coarse(self, op, cm, ck, cc):
            op.coarse_level.host_updates.append(RankOne(k, u))

    mg.operator.rank_one_terms = [Stiff()]
    level.assemble_coarsest(1.0, 1.0, 1.0)
    ref = np.linalg.inv(0.5 * (a + a.T) + k * np.outer(u, u))
    got = level.inverse.numpy().astype(np.float64)
    # float32 storage of the inverse: measured 1e-7 of its largest entry
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    assert np.abs(got @ u).max() < 1e-3 * np.abs(np.linalg.inv(a) @ u).max()  # the stiff mode is in it


def test_spd_inverse_against_numpy():
    """The coarsest inverse through the Cholesky factor (by halves, down to 64) against
    numpy's inverse, for an SPD matrix of 594 unknowns (implant_inflate's coarsest) and,
    falling back to numpy's, an indefinite one."""
    from voxcol.implicit.multigrid import spd_inverse

    rng = np.random.default_rng(5)
    m = rng.normal(size=(594, 594))
    spd = m @ m.T + 1e-2 * np.eye(594)  # condition number 2.3e5
    ref = np.linalg.inv(spd)
    # float64 throughout: measured 2.2e-12 of the largest entry (two ways of rounding)
    np.testing.assert_allclose(spd_inverse(spd), ref, rtol=0, atol=1e-7 * np.abs(ref).max())
    indefinite = 0.5 * (m + m.T)
    np.testing.assert_allclose(spd_inverse(indefinite), np.linalg.inv(indefinite), rtol=0, atol=1e-12)


def test_galerkin_map_and_merge_against_numpy():
    """``GalerkinMap`` (R A P through a map found from the sparsity, summed by
    ``galerkin_gather`` over two threads' ranges) and ``merge_layout`` against numpy's
    dense R A P of a random block pattern with repeated blocks and a trilinear P."""
    from voxcol.implicit.multigrid import GalerkinMap, balanced_cuts, merge_layout
    from voxcol.kernels import multigrid as mgk

    rng = np.random.default_rng(7)
    grid = np.stack(np.meshgrid(*[np.arange(5) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    n = len(grid)
    p_rows, p_cols, p_w, nodes = trilinear_prolongation(grid, 0.02, grid.min(axis=0))
    nc = len(nodes)
    rows = rng.integers(0, n, 700)
    cols = rng.integers(0, n, 700)
    rows[:50], cols[:50] = rows[50:100], cols[50:100]  # repeated blocks are summed
    blocks = rng.normal(size=(700, 3, 3)).astype(np.float32)
    m = GalerkinMap(rows, cols, p_rows, p_cols, p_w, n, nc, "cpu")
    out = wp.zeros(len(m.keys), dtype=wp.mat33)
    vals = wp.array(blocks, dtype=wp.mat33)
    cuts = balanced_cuts(m.row_ends, 2)
    assert cuts[0] == 0 < cuts[1] < cuts[2] == len(m.keys)
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        wp.launch(mgk.galerkin_gather, dim=hi - lo, inputs=[m.ends, m.src, m.weight, vals, out, lo])
    a = np.zeros((n, 3, n, 3))
    np.add.at(a, (rows, slice(None), cols, slice(None)), blocks.astype(np.float64))
    p = np.zeros((n, 3, nc, 3))
    np.add.at(p, (p_rows, slice(None), p_cols, slice(None)), p_w[:, None, None] * np.eye(3))
    a, p = a.reshape(3 * n, 3 * n), p.reshape(3 * n, 3 * nc)
    ref = (p.T @ a @ p).reshape(nc, 3, nc, 3)
    got = np.zeros_like(ref)
    got[m.keys // nc, :, m.keys % nc, :] = out.numpy()
    # float32 sums of ~12 products a block: measured 2e-7 of the largest entry
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    assert np.all(np.diff(m.keys) > 0) and np.count_nonzero(np.abs(ref).sum(axis=(1, 3))) == len(m.keys)
    # the union of a sorted pattern and a repeating, unsorted one
    first = np.unique(rng.integers(0, 1000, 300))
    second = rng.integers(0, 1200, 80)
    merged, (pos1, pos2) = merge_layout([first, second])
    np.testing.assert_array_equal(merged, np.union1d(first, second))
    np.testing.assert_array_equal(merged[pos1], first)
    np.testing.assert_array_equal(merged[pos2], second)


def test_vcycle_is_the_same_on_one_thread_and_two(tmp_path):
    """The cycle's row kernels split over the threads: each row is one thread's, so
    z = V r is bit-identical to the single-threaded cycle (levels forced past the
    split's threshold)."""
    from voxcol.implicit import multigrid

    sim = _in_contact(tmp_path)
    r_np = np.random.default_rng(3).normal(size=(sim.num_dofs, 3)).astype(np.float32)
    out = {}
    for threads in (1, 2):
        mg = _multigrid(sim, threads=threads)
        level = mg.operator.coarse_level
        r = wp.array(r_np * mg.mask.numpy()[:, None].astype(np.float32), dtype=wp.vec3)
        z = wp.zeros_like(r)
        old = multigrid.MIN_SPLIT_BLOCKS
        multigrid.MIN_SPLIT_BLOCKS = 0
        try:
            level.apply(r, z)
        finally:
            multigrid.MIN_SPLIT_BLOCKS = old
        out[threads] = z.numpy()
    assert np.abs(out[1]).max() > 0  # the positive control: the cycle did something
    np.testing.assert_array_equal(out[1], out[2])


def test_a_load_step_reuses_the_levels_while_cg_keeps_its_pace(tmp_path, monkeypatch):
    """Quasi-static Newton with the V-cycle: the levels are rebuilt at the first
    iterate and then only when CG slows down (``quasi_static.STALE_*``), and the load
    step converges as with a rebuild at every iterate."""
    from voxcol.implicit import quasi_static

    runs = {}
    for name, growth, slack in (("reuse", quasi_static.STALE_GROWTH, quasi_static.STALE_SLACK),
                                ("every", 1.0, -1e9)):
        monkeypatch.setattr(quasi_static, "STALE_GROWTH", growth)
        monkeypatch.setattr(quasi_static, "STALE_SLACK", slack)
        (tmp_path / name).mkdir()
        mg = _multigrid(_in_contact(tmp_path / name))
        level = mg.operator.coarse_level
        before = level.rebuilds
        info = mg.solve_equilibrium(1e-6, 30)
        assert info["converged"] and info["cg_converged"], name
        runs[name] = (info["steps"], level.rebuilds - before, info["iterations"])
    steps, rebuilds, _ = runs["every"]
    assert rebuilds == steps >= 2  # the control: every iterate rebuilds
    steps, rebuilds, _ = runs["reuse"]
    assert 1 <= rebuilds < steps


def test_stale_levels_out_of_budget_are_rebuilt_and_cg_goes_on(tmp_path, monkeypatch):
    """A direction on stale levels that runs out of its budget: the levels are rebuilt
    at the same iterate and CG starts again from the iterate it reached (not from zero),
    and the direction then meets its relative tolerance, checked with the operator's
    own product: |S (b - A dv)| <= tol |S b|."""
    from voxcol.implicit import quasi_static

    mg = _multigrid(_in_contact(tmp_path))
    level, h = mg.operator.coarse_level, 1.0
    mg._newton_buffers()
    mg.pcg.tolerance = 1e-4
    mg._fresh_rate = mg._last_rate = None
    mg._direction_with_staleness(h)  # the first: rebuilt, its pace measured
    calls, solve = [], mg.pcg.solve

    def recording(b, dv, cm, ck, cc, warm, **kw):  # kw: zero_start, the first direction's hint
        calls.append((warm, np.abs(dv.numpy()).max(), level.rebuilds))
        out = solve(b, dv, cm, ck, cc, warm, **kw)
        calls[-1] += out
        return out

    monkeypatch.setattr(mg.pcg, "solve", recording)
    monkeypatch.setattr(quasi_static, "STALE_SLACK", 0.0)
    mg._fresh_rate = mg._last_rate = 0.01  # a budget of one iteration on the kept levels
    before = level.rebuilds
    total, res, ok = mg._direction_with_staleness(h)
    assert len(calls) == 2 and level.rebuilds == before + 1
    (warm0, _, rebuilds0, it0, _, ok0), (warm1, start1, rebuilds1, it1, _, ok1) = calls
    assert not warm0 and rebuilds0 == before and it0 == 1 and not ok0  # the kept levels ran out
    assert warm1 and start1 > 0.0 and rebuilds1 == before + 1  # rebuilt, and started where it stopped
    assert ok and ok1 and total == it0 + it1
    mask = mg.operator.mask.numpy()[:, None]
    ad = wp.zeros_like(mg.dv)
    mg.operator.product(mg.dv, ad, 1.0, h * h, h)
    b = mg.b.numpy() * mask
    r = (mg.b.numpy() - ad.numpy()) * mask
    # the true residual, not CG's recurrence: measured 0.77 tol (CG's own 7.7e-5 after
    # 1 + 21 iterations); 1 % for the recurrence's float32 drift
    assert np.linalg.norm(r) <= 1.01 * mg.pcg.tolerance * np.linalg.norm(b)


def test_scalar_transfers_are_the_block_transfers_bit_for_bit(tmp_path):
    """P and R through their scalar weights (``kernels/transfer.py``) give the same
    vectors as the block-sparse products they replace, bit for bit, on every level of
    a scene in contact; the largest weight 1e-6 off (about 8 ulp) is seen (the
    positive control)."""
    from voxcol.kernels import multigrid as mgk
    from voxcol.kernels import transfer as tk

    level = _multigrid(_in_contact(tmp_path)).operator.coarse_level
    rng = np.random.default_rng(7)
    checked = 0
    for lv in level.levels[:-1]:
        for m, w, add in ((lv.p, lv.p_weights, True), (lv.r, lv.r_weights, False)):
            x = wp.array(rng.normal(size=(m.ncol, 3)).astype(np.float32), dtype=wp.vec3)
            y0 = rng.normal(size=(m.nrow, 3)).astype(np.float32)
            ya, yb = wp.array(y0, dtype=wp.vec3), wp.array(y0, dtype=wp.vec3)
            block_kernel, scalar_kernel = ((mgk.bsr_product_add, tk.weighted_product_add) if add
                                           else (mgk.bsr_product, tk.weighted_product))
            wp.launch(block_kernel, dim=m.nrow, inputs=[m.offsets, m.columns, m.values, x, ya, 0])
            wp.launch(scalar_kernel, dim=m.nrow, inputs=[m.offsets, m.columns, w, x, yb, 0])
            assert np.array_equal(ya.numpy(), yb.numpy())
            off = w.numpy().copy()
            off[np.argmax(off)] *= np.float32(1.0 + 1e-6)
            wp.launch(scalar_kernel, dim=m.nrow, inputs=[m.offsets, m.columns, wp.array(off, dtype=float), x,
                                                         yc := wp.array(y0, dtype=wp.vec3), 0])
            assert not np.array_equal(ya.numpy(), yc.numpy())
            checked += 1
    assert checked >= 4


def test_rebuild_sums_are_the_scatter_bit_for_bit(tmp_path):
    """The elastic blocks' sum as a gather split over threads (``sum_blocks``) against
    the sequential scatter it replaces, bit for bit; the contact slots' non-zero flags
    against numpy's test."""
    from voxcol.kernels import multigrid as mgk

    mg = _multigrid(_in_contact(tmp_path), threads=2)
    level = mg.operator.coarse_level
    _, _, vals_e, index, unique_rows, _ = level._elastic
    rows, cols, vals = level._triplets
    u = len(unique_rows)
    ref = wp.zeros(u, dtype=wp.mat33)
    wp.launch(mgk.scatter_blocks, dim=index.shape[0], inputs=[index, vals_e, ref])
    assert np.array_equal(vals.numpy()[:u], ref.numpy())
    count = rows.shape[0] - u
    flags = wp.zeros(count, dtype=wp.int32)
    wp.launch(mgk.nonzero_blocks, dim=count, inputs=[vals, u, flags])
    expected = np.any(vals.numpy()[u:] != 0.0, axis=(1, 2))
    assert expected.any() and not expected.all()  # both kinds present: the comparison can fail
    assert np.array_equal(flags.numpy() != 0, expected)


def test_recorded_cycle_follows_the_rebuilds(tmp_path):
    """The V-cycle's recorded launches are kept between solves on the same levels and
    recorded again after a rebuild (which replaces the levels' matrices)."""
    mg = _multigrid(_in_contact(tmp_path))
    level, ws = mg.operator.coarse_level, mg.pcg.ws
    first = level._ops(ws.r, ws.z)
    assert level._ops(ws.r, ws.z) is first
    level.stale = True
    mg.assemble(1.0, mg.dt ** 2, mg.dt)
    assert level._ops(ws.r, ws.z) is not first


def test_cycle_started_by_the_cg_update_is_the_whole_cycle_bit_for_bit(tmp_path):
    """CG's update writes the finest level's first sweep D^-1 r itself
    (``cg_update_residual_smooth``) and the cycle skips it: z is the whole cycle's bit
    for bit (here with alpha = 0, p.Ap = 0, so r is left as it is)."""
    from voxcol.kernels import multigrid as mgk

    mg = _multigrid(_in_contact(tmp_path))
    level, ws, n = mg.operator.coarse_level, mg.pcg.ws, mg.num_dofs
    rng = np.random.default_rng(3)
    ws.r.assign(rng.normal(size=(n, 3)).astype(np.float32))
    level.apply(ws.r, ws.z)
    whole = ws.z.numpy().copy()
    ws.z.zero_()
    level.levels[0].x.zero_()
    ws.sc.zero_()
    wp.launch(mgk.cg_update_residual_smooth, dim=n,
              inputs=[ws.p, ws.ap, ws.sc, mg.dv, ws.r, level.levels[0].dinv, level.levels[0].x])
    for step in level._ops(ws.r, ws.z, started=True):
        step()
    assert np.array_equal(ws.z.numpy(), whole) and np.abs(whole).max() > 0.0


def test_stable_order_is_numpys_stable_argsort():
    """The Galerkin maps' sort by distinct composite keys against numpy's stable
    argsort, on keys with many repeats (where an unstable sort of the keys alone would
    differ: the positive control) and past the overflow guard."""
    from voxcol.implicit.multigrid import stable_order

    rng = np.random.default_rng(11)
    keys = rng.integers(0, 50, 20000).astype(np.int64)
    ref = np.argsort(keys, kind="stable")
    assert np.array_equal(stable_order(keys, 50), ref)
    assert not np.array_equal(np.argsort(keys, kind="quicksort"), ref)
    assert np.array_equal(stable_order(keys, 2 ** 60), ref)  # the guard: numpy's stable sort itself
    assert len(stable_order(np.zeros(0, np.int64), 10)) == 0
