"""The implicit solver's two-level preconditioner (``kernels/coarse.py``): the coarse
matrix against P^T A P from the matrix-free product, its correction against numpy,
and CG with it against CG without."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from voxcol.scene import load_scene

SCENE = (Path(__file__).parent / "data" / "mini.toml").read_text().replace(
    "viscosity = 0.05\n", "viscosity = 0.05\npoisson_ratio = 0.45\n")


def _world(tmp_path, coarse, device="cpu", **extra):
    p = tmp_path / "mini.toml"
    p.write_text(SCENE)
    over = ["simulation.integrator=implicit", "simulation.substeps=5", f"simulation.coarse={coarse}",
            f"simulation.device={device}"] + [f"simulation.{k}={v}" for k, v in extra.items()]
    return load_scene(p, over).build()


def _in_contact(world):
    for _ in range(12):  # the pusher presses into the block
        world.simulator.step(5)
    assert world.collisions["touch"].num_contacts > 0
    return world.simulator


def _prolongation(sim) -> np.ndarray:
    """P as a dense (3 n, 3 N_c) matrix from the aggregate map."""
    level = sim.operator.coarse_level
    agg = level.aggregate.numpy()
    P = np.zeros((3 * sim.num_dofs, 3 * level.num_aggregates))
    for i in np.flatnonzero(agg >= 0):
        for d in range(3):
            P[3 * i + d, 3 * agg[i] + d] = 1.0
    return P


def test_coarse_matrix_is_galerkin_product_of_the_operator(tmp_path, device):
    sim = _in_contact(_world(tmp_path, 2, device))
    cm, ck, cc = 1.3, 2.0e-5, 4.0e-3
    level = sim.operator.coarse_level
    level.stale = True
    sim.compute_forces(with_springs=False)
    sim.assemble(cm, ck, cc)
    assert level.num_aggregates > 8 and sim.num_slots > 0 and sim.model.num_cells > 0
    agg = level.aggregate.numpy()
    assert np.array_equal(agg >= 0, sim.mask.numpy() > 0)  # constrained vertices belong to none
    P = _prolongation(sim)
    # Reference: P^T S A S P, a column per coarse unknown, from the fine product.
    ref = np.zeros((P.shape[1], P.shape[1]))
    y = wp.zeros(sim.num_dofs, dtype=wp.vec3, device=sim.device)
    for k in range(P.shape[1]):
        sim.product(wp.array(P[:, k].reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=sim.device), y,
                    cm, ck, cc)
        ref[:, k] = P.T @ y.numpy().reshape(-1).astype(np.float64)
    got = level.matrix.numpy().astype(np.float64)
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=2e-4 * np.abs(ref).max())
    np.testing.assert_allclose(got, got.T, rtol=0, atol=1e-5 * np.abs(ref).max())
    assert np.all(np.linalg.eigvalsh(0.5 * (got + got.T)) > 0)


def test_coarse_correction_adds_p_ainv_pt_r(tmp_path, device):
    sim = _in_contact(_world(tmp_path, 2, device))
    P = _prolongation(sim)
    rng = np.random.default_rng(3)
    r_np = rng.normal(size=(sim.num_dofs, 3)).astype(np.float32) * sim.mask.numpy()[:, None]
    z_np = rng.normal(size=(sim.num_dofs, 3)).astype(np.float32)
    r = wp.array(r_np, dtype=wp.vec3, device=sim.device)
    z = wp.array(z_np, dtype=wp.vec3, device=sim.device)
    sc = wp.zeros(8, dtype=float, device=sim.device)
    level = sim.operator.coarse_level
    level.correct(r, z, sc)
    ac = level.matrix.numpy().astype(np.float64)
    e = P @ np.linalg.solve(0.5 * (ac + ac.T), P.T @ r_np.reshape(-1))
    np.testing.assert_allclose(z.numpy().reshape(-1), z_np.reshape(-1) + e, rtol=1e-3, atol=1e-4 * np.abs(e).max())
    assert sc.numpy()[1] == pytest.approx(float(r_np.reshape(-1) @ e), rel=1e-3)
    # the CG loop's fused kernels do the same: restrict in the update, prolong in the direction
    from voxcol.kernels import coarse as ck_kernels

    zero = wp.zeros_like(r)
    z2 = wp.array(z_np, dtype=wp.vec3, device=sim.device)
    r2 = wp.array(r_np, dtype=wp.vec3, device=sim.device)
    sc2 = wp.zeros(8, dtype=float, device=sim.device)
    level.rc.zero_()
    wp.launch(ck_kernels.cg_update_restrict, dim=sim.num_dofs, device=sim.device,  # sc2[2] = 0: alpha = 0
              inputs=[zero, zero, sim.pinv, sc2, wp.zeros_like(r), r2, z2, level.aggregate, level.rc])
    np.testing.assert_allclose(level.rc.numpy(), P.T @ r_np.reshape(-1), rtol=1e-5, atol=1e-6)
    level.solve_op()()
    wp.launch(ck_kernels.coarse_dot, dim=1, inputs=[level.rc, level.ec, sc2], device=sim.device)
    p2 = wp.zeros_like(r)
    wp.launch(ck_kernels.cg_direction_prolong, dim=sim.num_dofs, inputs=[z2, level.ec, level.aggregate, sc2, p2],
              device=sim.device)
    pinv = sim.pinv.numpy().astype(np.float64)
    block = np.einsum("nij,nj->ni", pinv, r_np).reshape(-1)
    np.testing.assert_allclose(z2.numpy().reshape(-1), block + e, rtol=1e-3, atol=1e-4 * np.abs(e).max())
    np.testing.assert_allclose(p2.numpy(), z2.numpy(), rtol=1e-6, atol=1e-9)  # sc2[0] = 0: beta = 0
    assert sc2.numpy()[1] == pytest.approx(float(r_np.reshape(-1) @ (block + e)), rel=1e-3)


def test_cg_with_the_coarse_level_needs_fewer_iterations_for_the_same_step(tmp_path):
    """Aggregates of one vertex make the coarse space every free unknown (the additive
    preconditioner is then D^-1 + A^-1, condition number at most 1 + max eig D^-1 A);
    aggregates of two spacings lie between that and block Jacobi alone. All reach the
    same step."""
    runs = {}
    for coarse in (0, 0.25, 2):
        sim = _in_contact(_world(tmp_path, coarse, tolerance=1e-4, max_iterations=1000, coarse_refresh=1))
        sim.step(5)
        runs[coarse] = (sim.max_iterations_in_frame, np.concatenate([b.positions.numpy() for b in sim.bodies]),
                        sim.converged_in_frame)
    assert all(run[2] for run in runs.values())
    iterations = {coarse: run[0] for coarse, run in runs.items()}
    assert iterations[0.25] < 0.75 * iterations[0] and iterations[0.25] < iterations[2] < iterations[0], iterations
    for coarse in (0.25, 2):
        np.testing.assert_allclose(runs[coarse][1], runs[0][1], rtol=0, atol=1e-6)


def test_coarse_aggregates_grow_to_fit_the_cap(tmp_path):
    sim = _in_contact(_world(tmp_path, 0.25))
    free = int((sim.mask.numpy() > 0).sum())
    assert sim.operator.coarse_level.num_aggregates == free  # one vertex each at an edge of a quarter spacing
    from voxcol.implicit import ImplicitSimulator

    capped = ImplicitSimulator(sim.bodies, sim.collisions, sim.drivers, dt=sim.dt, coarse=1, max_coarse_unknowns=60)
    capped.step(1)
    level = capped.operator.coarse_level
    assert 3 * level.num_aggregates <= 60 and level.edge > 1.0


def test_coarse_solve_kernel_is_a_matrix_vector_product(device):
    """The device path of the coarse solve (CUDA; the CPU uses numpy on the same arrays)."""
    from voxcol.kernels import coarse as ck_kernels

    rng = np.random.default_rng(5)
    a = rng.normal(size=(30, 30)).astype(np.float32)
    x = rng.normal(size=30).astype(np.float32)
    y = wp.zeros(30, dtype=float, device=device)
    wp.launch(ck_kernels.coarse_solve, dim=30, device=device,
              inputs=[wp.array(a, dtype=float, device=device), wp.array(x, dtype=float, device=device), y])
    np.testing.assert_allclose(y.numpy(), a @ x, rtol=1e-5, atol=1e-5)
