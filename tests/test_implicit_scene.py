"""A scene run with simulation.integrator = "implicit": the runner, its CG columns,
the USD metadata and the CLI summary."""

from pathlib import Path

import numpy as np
import pytest
from pxr import Usd

from voxcol.implicit import ImplicitSimulator
from voxcol.runner import run_scene
from voxcol.scene import load_scene
from voxcol.schema import SceneError
from voxcol.parallel import resolve_threads
from voxcol.simulator import Simulator

# The reliability tests' small scene, with tissue-like materials (nu = 0.45).
SCENE = (Path(__file__).parent / "data" / "mini.toml").read_text().replace(
    "viscosity = 0.05\n", "viscosity = 0.05\npoisson_ratio = 0.45\n").replace(
    "youngs_modulus = 20000.0\n", "youngs_modulus = 20000.0\npoisson_ratio = 0.45\n")


CG_COLUMNS = ("cg_iterations_max", "cg_iterations_mean", "cg_residual_max", "cg_converged")


@pytest.fixture
def mini(tmp_path):
    p = tmp_path / "mini.toml"
    p.write_text(SCENE)
    return p


def test_implicit_scene_runs_converges_and_touches(mini, tmp_path):
    # 5 substeps a frame: dt = 4 ms, far above the explicit limit of this scene.
    over = ["simulation.integrator=implicit", "simulation.substeps=5"]
    scene = load_scene(mini, over)
    with pytest.raises(SceneError, match="stability limit"):
        load_scene(mini, ["simulation.substeps=5"]).build()
    result = run_scene(scene, usd=tmp_path / "m.usda")
    sim = result.world.simulator
    assert isinstance(sim, ImplicitSimulator) and sim.threads == resolve_threads(0)
    assert sim.dt > sim.stability_limit().dt_max
    assert sim.model.num_cells > 0  # poisson_ratio 0.45: both bodies carry the volume term
    assert result.status == "completed" and result.frames == 4 and result.exit_code == 0
    rows = result.metrics
    for row in rows:
        for key in CG_COLUMNS:
            assert key in row
        assert row["cg_converged"] is True
        assert 0 < row["cg_iterations_max"] <= sim.max_iterations
        assert 0 < row["cg_iterations_mean"] <= row["cg_iterations_max"]
        assert row["cg_residual_max"] <= sim.tolerance
    assert max(r["contacts"] for r in rows) > 0
    assert rows[-1]["touch.force_on_a_z_N"] > 0  # the block pushes the pusher back up
    for key in CG_COLUMNS:
        assert key in result.metrics_path.read_text().splitlines()[0]
    assert np.isfinite(rows[-1]["block.max_displacement_m"])
    stage = Usd.Stage.Open(str(tmp_path / "m.usda"))
    meta = dict(stage.GetRootLayer().customLayerData)
    assert meta["integrator"] == "implicit" and meta["threads"] == sim.threads
    text = result.summary()
    assert "implicit CG" in text and "converged in every frame" in text


def test_explicit_scene_has_no_cg_columns_and_records_its_integrator(mini, tmp_path):
    result = run_scene(mini, usd=tmp_path / "e.usda", frames=1)
    assert isinstance(result.world.simulator, Simulator)
    assert not isinstance(result.world.simulator, ImplicitSimulator)
    assert not any(k in result.metrics[0] for k in CG_COLUMNS)
    stage = Usd.Stage.Open(str(tmp_path / "e.usda"))
    assert dict(stage.GetRootLayer().customLayerData)["integrator"] == "explicit"
    assert "implicit CG" not in result.summary()


def test_unconverged_frames_are_named_in_the_summary(mini, tmp_path):
    over = ["simulation.integrator=implicit", "simulation.substeps=5", "simulation.tolerance=1e-9",
            "simulation.max_iterations=1"]
    result = run_scene(mini, usd=tmp_path / "u.usda", frames=2, overrides=over)
    assert result.status == "completed"
    assert not all(r["cg_converged"] for r in result.metrics)
    text = result.summary()
    assert "CG did not converge in" in text and "max_iterations" in text


@pytest.mark.parametrize("key, value, problem", [
    ("integrator", "backward", "must be one of explicit, implicit"),
    ("tolerance", "0", "must be > 0"),
    ("max_iterations", "0", "must be >= 1"),
])
def test_integrator_keys_are_checked(mini, key, value, problem):
    with pytest.raises(SceneError, match=problem):
        load_scene(mini, [f"simulation.{key}={value}"])


def test_contact_meter_samples_the_end_of_each_implicit_step(mini):
    """Backward Euler applies the end-of-step force over a step: the frame's meter
    mean is the mean of the contact forces at the end of its steps, and after a step
    the collision holds the contacts of the end state."""
    from voxcol.metrics import ContactForceMeter

    world = load_scene(mini, ["simulation.integrator=implicit", "simulation.substeps=5"]).build()
    sim = world.simulator
    col = next(iter(world.collisions.values()))
    meter = ContactForceMeter(col)
    sim.observers.append(meter)
    for _ in range(12):  # until the pusher touches
        sim.step(5)
        meter.mean()
    ends = []
    for _ in range(3):
        sim.step(1)
        ends.append(col.total_contact_force()[0])
        positions = col.body_b.positions.numpy().copy()
        col.apply()  # detection at the end state again: the same contacts, the same force
        np.testing.assert_allclose(col.total_contact_force()[0], ends[-1], rtol=1e-6, atol=1e-12)
        np.testing.assert_array_equal(col.body_b.positions.numpy(), positions)
    assert meter.substeps == 3
    assert abs(ends[-1][2]) > 0
    np.testing.assert_allclose(meter.mean(), np.mean(ends, axis=0), rtol=1e-5)


def test_threaded_product_matches_one_thread(mini):
    """The CG product split over 2 threads (private buffers, fixed-order sum) gives
    the one-thread run within float rounding, and repeats bit for bit."""
    def run(threads):
        over = ["simulation.integrator=implicit", "simulation.substeps=5", f"simulation.threads={threads}"]
        world = load_scene(mini, over).build()
        assert world.simulator.threads == threads
        for _ in range(14):
            world.simulator.step(5)
        return np.concatenate([b.positions.numpy() for b in world.bodies.values()])

    one, two, again = run(1), run(2), run(2)
    np.testing.assert_array_equal(two, again)
    np.testing.assert_allclose(two, one, rtol=0, atol=1e-6)


def test_quasi_static_run_reports_each_load_step(mini, tmp_path):
    """simulation.quasi_static: each frame is a load step solved to equilibrium; the
    metrics carry its steps and final residual, and the pusher's reaction at each
    depth matches the elastic balance (the net force on the free vertices is below
    the tolerance)."""
    over = ["simulation.integrator=implicit", "simulation.quasi_static=true", "simulation.frames=4",
            "simulation.equilibrium_tolerance=1e-4", "simulation.equilibrium_step_tolerance=1e-6"]
    result = run_scene(load_scene(mini, over), usd=tmp_path / "q.usda")
    assert result.status == "completed" and result.frames == 4
    rows = result.metrics
    for row in rows:
        assert row["equilibrium_converged"] is True and row["equilibrium_residual_N"] <= 1e-4
        assert row["equilibrium_step_m"] <= 1e-6  # the step test asked for
        assert row["equilibrium_steps"] >= 1 and row["cg_converged"] is True  # >= 1: the step is measured
    sim = result.world.simulator
    assert sim.residual_force()[0] <= 1e-4
    for b in result.world.bodies.values():
        assert not np.any(b.velocities.numpy())
    assert rows[-1]["touch.force_on_a_z_N"] > 0
    header = result.metrics_path.read_text().splitlines()[0]
    assert "equilibrium_residual_N" in header and "equilibrium_step_m" in header
    assert "load steps, quasi-static" in result.summary() and "equilibrium" in result.summary()
    assert "largest final Newton step" in result.summary()
    assert "that took a Newton iteration" not in result.summary()  # every load step took one here
    # A load step already settled at its start (no iteration, a few ms) counts in the median of
    # all; the summary then gives the median of those that moved beside it.
    rows[0]["equilibrium_steps"], rows[0]["wall_time_s"] = 0, 1e-3
    walls = [r["wall_time_s"] for r in rows]
    moving = f"{float(np.median(walls[1:])):.3g} s over the 3 that took a Newton iteration"
    assert f"median wall time per load step {float(np.median(walls)):.3g} s ({moving})" in result.summary()
    stage = Usd.Stage.Open(str(tmp_path / "q.usda"))
    assert dict(stage.GetRootLayer().customLayerData)["quasi_static"] is True


def test_an_unmet_step_tolerance_leaves_the_load_step_unsettled(mini, tmp_path):
    """simulation.equilibrium_step_tolerance reaches the load step: at 1e-12 m, below the
    float32 rounding of the positions (about 1e-9 m here), no load step settles within
    its 3 iterations although the net force does (the same run at 1e-6 m settles it,
    test above); the summary warns, naming the key."""
    over = ["simulation.integrator=implicit", "simulation.quasi_static=true", "simulation.frames=1",
            "simulation.equilibrium_step_tolerance=1e-12", "simulation.equilibrium_max_steps=3"]
    result = run_scene(load_scene(mini, over), usd=tmp_path / "q.usda")
    row = result.metrics[0]
    assert row["equilibrium_steps"] == 3 and row["equilibrium_converged"] is False
    assert row["equilibrium_residual_N"] <= 1e-4 and row["equilibrium_step_m"] > 1e-12
    assert "no equilibrium within 3 steps" in result.summary() and "equilibrium_step_tolerance" in result.summary()


def test_quasi_static_needs_the_implicit_integrator(mini):
    with pytest.raises(SceneError, match="simulation.quasi_static.*needs integrator"):
        load_scene(mini, ["simulation.quasi_static=true"])
