"""The threaded CPU substep: 1 and N threads agree, N threads repeat bit for bit, the
private-buffer reduce is the sum numpy makes, and the worker pool behaves."""

import os
import threading

import numpy as np
import pytest
import warp as wp

from voxcol.bench.common import VERTEX_RULE
from voxcol.kernels import integrate as ik
from voxcol.parallel import WorkerPool, resolve_threads, split_range
from voxcol.scene import load_scene
from voxcol.simulator import Simulator

# A small press already in contact: the tissue's springs (~40k) are split over the
# threads, the indenter's go whole to one thread, and the collision runs from the first
# substep, so every path of the threaded substep is exercised.
# The paper's line rule, as the scene had it when these were measured (the threading is
# the subject, not the contact rule).
SMALL_PRESS = [*VERTEX_RULE["cylinder_press"], "bodies.tissue.spacing=0.005", "bodies.tissue.size=[0.06, 0.06, 0.03]",
               "bodies.tissue.layers=[{thickness = 0.005, material = \"skin\"}, {thickness = 0.025, material = \"fat\"}]",
               "bodies.indenter.spacing=0.005", "collisions.press.radius=0.005",
               "bodies.indenter.center=[0.0, 0.0, 0.0135]", "simulation.integrator=explicit", "simulation.substeps=600",
               "drivers.press.times=[0.0, 0.05]", "drivers.press.displacements=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.004]]"]
SUBSTEPS = 40


def run_press(threads: int, substeps: int = SUBSTEPS):
    world = load_scene("cylinder_press", overrides=SMALL_PRESS + [f"simulation.threads={threads}"]).build("cpu")
    sim = world.simulator
    assert sim.threads == threads
    contacts = 0
    for _ in range(substeps):
        sim.step(1)
        contacts = max(contacts, world.collisions["press"].num_contacts)
    state = {name: (b.positions.numpy().copy(), b.velocities.numpy().copy(), b.forces.numpy().copy())
             for name, b in world.bodies.items()}
    world.plan = sim.plan
    sim.close()
    return world, state, contacts


def test_the_small_press_splits_the_tissue_springs_and_touches():
    world, _, contacts = run_press(3, substeps=5)
    plan = world.plan
    cuts = plan.spring_cuts
    # thread 0 also runs the collision and the cells, so in so small a scene it may take no springs
    assert len(cuts) == 4 and cuts[0] == 0 and cuts[-1] == sum(b.num_springs for b in world.bodies.values())
    assert cuts[1] < cuts[2] < cuts[3] and cuts[0] <= cuts[1]
    assert contacts > 0


@pytest.mark.parametrize("threads", [2, 3])
def test_one_and_n_threads_agree_to_float_rounding(threads):
    world, one, c1 = run_press(1)
    _, many, cn = run_press(threads)
    assert c1 == cn > 0
    dt = world.simulator.dt
    for name in one:
        x1, v1, f1 = one[name]
        xn, vn, fn = many[name]
        np.testing.assert_allclose(xn, x1, rtol=0, atol=1e-7)  # [m], float32 rounding at ~5 cm
        # A velocity is a position difference over dt, so positions that agree to 1e-7 m
        # allow velocities that differ by 1e-7 m / dt (the stiff cell volume term carries
        # such differences from substep to substep).
        np.testing.assert_allclose(vn, v1, rtol=0, atol=1e-7 / dt)
        # Forces follow positions through the stiffness: 1e-7 m times the stiffest
        # vertex's row sum (springs, cells and its contacts).
        ks, _ = world.simulator.stability_rows(world.bodies[name])  # springs, cells and contacts per vertex
        stiffest = ks.max()
        np.testing.assert_allclose(fn, f1, rtol=0, atol=max(1e-4 * np.abs(f1).max(), 1e-7 * stiffest))
        assert not np.array_equal(xn, x1) or name == "indenter"  # a different (but fixed) sum order


def test_n_threads_repeat_bit_for_bit():
    _, a, _ = run_press(3)
    _, b, _ = run_press(3)
    for name in a:
        for u, v in zip(a[name], b[name]):
            assert np.array_equal(u, v), name


def test_one_thread_is_the_single_launch_path():
    """threads=1 records one launch per kernel over the whole model."""
    world = load_scene("cylinder_press", overrides=SMALL_PRESS + ["simulation.threads=1"]).build("cpu")
    sim = world.simulator
    sim.step(1)
    plan = sim.plan
    assert plan.serial and len(plan.springs) == 1 and len(plan.springs[0]) == 1 and len(plan.integrate[0]) == 1
    assert plan.partials is None


def random_vec3(rng, *shape):
    return (rng.standard_normal((*shape, 3))).astype(np.float32)


def test_the_reduce_sums_the_private_buffers_in_row_order():
    rng = np.random.default_rng(3)
    n, rows = 1000, 3
    f0, p0 = random_vec3(rng, n), random_vec3(rng, rows, n)
    forces = wp.array(f0, dtype=wp.vec3, device="cpu")
    partials = wp.array(p0, dtype=wp.vec3, device="cpu")
    x = wp.zeros(n, dtype=wp.vec3, device="cpu")
    v = wp.zeros(n, dtype=wp.vec3, device="cpu")
    fixed = wp.zeros(n, dtype=float, device="cpu")  # all fixed: the kernel only reduces
    wp.launch(ik.integrate_with_partials, dim=n, inputs=[x, v, forces, partials, fixed, wp.vec3(0.0), 1.0, 1e-3],
              device="cpu")
    expected = f0.copy()
    for t in range(rows):
        expected = expected + p0[t]  # float32, row by row: the kernel's order
    np.testing.assert_array_equal(forces.numpy(), expected)
    assert not np.any(partials.numpy())


def test_the_fused_reduce_and_step_matches_numpy_on_vertex_ranges():
    rng = np.random.default_rng(4)
    n, rows = 1001, 2
    x0, v0, f0, p0 = random_vec3(rng, n), random_vec3(rng, n), random_vec3(rng, n), random_vec3(rng, rows, n)
    w0 = rng.random(n).astype(np.float32)
    w0[::7] = 0.0  # fixed vertices
    g, decay, dt = np.array([0.0, 0.0, -9.81], np.float32), np.float32(0.99), np.float32(1e-3)
    x, v, f = (wp.array(a, dtype=wp.vec3, device="cpu") for a in (x0, v0, f0))
    p = wp.array(p0, dtype=wp.vec3, device="cpu")
    w = wp.array(w0, dtype=float, device="cpu")
    for lo, hi in split_range(n, [1.0, 2.0, 1.0]):  # the threads' views, launched one after another
        wp.launch(ik.integrate_with_partials, dim=hi - lo, device="cpu",
                  inputs=[x[lo:hi], v[lo:hi], f[lo:hi], p[:, lo:hi], w[lo:hi], wp.vec3(*g), float(decay), float(dt)])
    total = f0 + p0[0] + p0[1]
    np.testing.assert_array_equal(f.numpy(), total)
    assert not np.any(p.numpy())
    free = w0 > 0
    v_ref = (v0 + dt * (total * w0[:, None] + g)) * decay
    np.testing.assert_allclose(v.numpy()[free], v_ref[free], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(x.numpy()[free], (x0 + dt * v_ref)[free], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(v.numpy()[~free], v0[~free])
    np.testing.assert_array_equal(x.numpy()[~free], x0[~free])


def test_thread_counts_resolve():
    assert resolve_threads(None) == resolve_threads(0) == (os.cpu_count() or 1)
    assert resolve_threads(3) == 3
    for bad in (-1, 1.5, "2", True):
        with pytest.raises(ValueError, match="threads"):
            resolve_threads(bad)


def test_split_range_covers_contiguously():
    assert split_range(10, [1, 1]) == [(0, 5), (5, 10)]
    assert split_range(10, [0, 1]) == [(0, 0), (0, 10)]
    r = split_range(1003, [0.3, 1, 1, 2])
    assert r[0][0] == 0 and r[-1][1] == 1003 and all(a[1] == b[0] for a, b in zip(r, r[1:]))
    with pytest.raises(ValueError):
        split_range(10, [0, 0])


def test_the_pool_runs_every_job_and_reraises():
    pool = WorkerPool(3)
    seen = []
    lock = threading.Lock()

    def job(i):
        with lock:
            seen.append((i, threading.current_thread().name))

    pool.run([lambda i=i: job(i) for i in range(3)])
    assert sorted(i for i, _ in seen) == [0, 1, 2]
    assert len({name for _, name in seen}) == 3

    def boom():
        raise RuntimeError("worker failed")

    with pytest.raises(RuntimeError, match="worker failed"):
        pool.run([None, boom, None])
    pool.run([None, None, None])  # still usable
    pool.close()
    assert pool.closed
    with pytest.raises(RuntimeError, match="closed"):
        pool.run([None, None, None])


def test_the_threaded_simulator_refuses_a_bad_thread_count(block):
    body = block()
    with pytest.raises(ValueError, match="threads"):
        Simulator([body], dt=1e-5, threads=-2)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs CUDA")
def test_cuda_ignores_threads(block):
    body = block(device="cuda")
    sim = Simulator([body], dt=1e-5, threads=4)
    assert sim.threads == 1
    sim.step(2)
