"""The benchmarks' shared scene and what bench step derives from it (not their timings)."""

import json
import subprocess
import sys

import pytest
import warp as wp

import voxcol
from voxcol.bench.common import STEP_WORLD, press_world, timed_runs
from voxcol.bench.step import recorded_launches

COARSE = ["bodies.tissue.spacing=0.005"]  # a small tissue: these tests time nothing


@wp.kernel
def _nothing(a: wp.array(dtype=float)):
    a[wp.tid()] = 0.0


def _step_world(device, threads=1, in_contact=True):
    return press_world(COARSE, threads=threads, **{**STEP_WORLD, "device": device, "in_contact": in_contact})


def test_press_world_keywords_are_the_scene_keys_a_user_would_set(device):
    world = press_world(integrator="implicit", substeps=3, device=device, max_iterations=77, tolerance=1e-5, coarse=0)
    user = voxcol.load_scene("cylinder_press", overrides=[
        "simulation.integrator=implicit", "simulation.substeps=3", "simulation.max_iterations=77",
        "simulation.tolerance=1e-5", "simulation.coarse=0"])
    sim = world.simulator
    assert world.scene.simulation == user.simulation
    assert (sim.max_iterations, sim.tolerance, sim.dt) == (77, 1e-5, user.dt)
    sim.close()


def test_in_contact_starts_the_indenter_one_contact_radius_above_the_tissue(device):
    def gap(world):
        col = world.collisions["press"]
        g = col.body_a.positions_np()[:, 2].min() - col.body_b.positions_np()[:, 2].max()
        world.simulator.close()
        return g, col.radius

    near, radius = gap(_step_world(device))
    far, _ = gap(_step_world(device, in_contact=False))
    # Measured: near - radius = -5.6e-11 m (float32 positions near 1e-2 m round to
    # ~1e-9 m), so 1 um is loose but far under the 0.5 mm the override moves the
    # indenter; the control (far = 3.0 mm, the scene's own start) shows it moved.
    assert near == pytest.approx(radius, abs=1e-6)
    assert far > radius + 4e-4


def test_timed_runs_report_every_stage_of_the_profile_and_the_contacts(device):
    world = _step_world(device)
    sim = world.simulator
    sim.step(50)  # into contact: the indenter starts at the contact radius, moving in
    # One repeat: medians of separately sorted samples need not add up, one run's do
    # (each stage is timed inside the run's interval).
    (m,) = timed_runs([sim], substeps=5, repeats=1)
    sim.close()
    # bench step prints these keys, a missing one as 0: each stage costs something.
    assert {"springs", "collision", "integrate", "drivers"} <= m.keys()
    assert all(m[k] > 0.0 for k in ("total", "springs", "collision", "integrate", "drivers"))
    assert m["contacts"] > 0
    assert m["total"] >= m["springs"] + m["collision"] + m["integrate"] + m["drivers"]


def test_recorded_launches_counts_what_a_one_thread_substep_replays(device, monkeypatch):
    world = _step_world(device)
    sim = world.simulator
    sim.step(1)  # records the substep's launches
    launch_type = type(wp.launch(_nothing, dim=1, inputs=[wp.zeros(1, dtype=float, device=device)], device=device,
                                 record_cmd=True))
    replayed = []
    replay = launch_type.launch

    def counted(self, *args, **kwargs):
        replayed.append(self.kernel.key)
        return replay(self, *args, **kwargs)

    monkeypatch.setattr(launch_type, "launch", counted)
    sim.step(1)
    sim.close()
    # One spring launch over the model's springs and one integration over its vertices.
    assert len(replayed) == recorded_launches(sim) == 2


def test_no_core_module_imports_the_bench_package():
    # A fresh interpreter imports every module of the core; the control at the end
    # shows sys.modules does record a transitive import of voxcol.bench.
    code = """
import importlib, json, pkgutil, sys
import voxcol, voxcol.collision, voxcol.kernels
names = []
for pkg in (voxcol, voxcol.collision, voxcol.kernels):
    for m in pkgutil.iter_modules(pkg.__path__, pkg.__name__ + "."):
        if m.name not in ("voxcol.bench", "voxcol.__main__"):
            importlib.import_module(m.name)
            names.append(m.name)
found = sorted(m for m in sys.modules if m.startswith("voxcol.bench"))
import voxcol.bench.step
print(json.dumps({"imported": names, "found": found, "control": "voxcol.bench.common" in sys.modules}))
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert {"voxcol.cli", "voxcol.simulator", "voxcol.implicit", "voxcol.runner",
            "voxcol.collision.detector", "voxcol.kernels.springs"} <= set(result["imported"])
    assert result["found"] == []
    assert result["control"]
