"""End to end: bundled scenes run, write USD that pxr reads back, and the physics shows."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from voxcol.body import signed_volume
from voxcol.bench.common import VERTEX_RULE
from voxcol.runner import run_scene
from voxcol.usd_writer import validate_stage

ROOT = Path(__file__).resolve().parents[1]
# Coarse and short versions of the bundled scenes, so the suite stays quick; the
# physics checked is the same as at full resolution.
_COARSE_PRESS = ["bodies.tissue.spacing=0.005", "bodies.indenter.spacing=0.005", "bodies.tissue.size=[0.06, 0.06, 0.03]",
                 "bodies.tissue.layers=[{thickness = 0.005, material = \"skin\"}, {thickness = 0.025, material = \"fat\"}]",
                 "collisions.press.radius=0.005", "drivers.press.times=[0.0, 0.05, 0.15]",
                 "drivers.press.displacements=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.0005], [0.0, 0.0, -0.0035]]",
                 # the sharp rim these tests were measured with (the bundled one is rounded to 5 mm, one
                 # cell of this 5 mm indenter); their subjects are the run, the output and the metrics
                 "bodies.indenter.edge_radius=0.0"]
# The scene's surface rule: the indenter starts 0.5 mm above the skin and ends 3 mm
# past touching.
FAST_PRESS = _COARSE_PRESS + ["bodies.indenter.center=[0.0, 0.0, 0.0105]"]
# The paper's line rule as the scene had it, for tests whose subject is not the contact
# rule: the indenter starts 0.5 mm beyond the 5 mm radius.
FAST_PRESS_LINE = [*VERTEX_RULE["cylinder_press"], *_COARSE_PRESS, "bodies.indenter.center=[0.0, 0.0, 0.0155]"]
FAST_FILL = ["bodies.expander.spacing=0.006", "bodies.tissue.spacing=0.006", "collisions.pocket.radius=0.006",
             "simulation.frames=6",
             "drivers.fill.times=[0.0, 0.3]", "drivers.fill.volumes_ml=[180.0, 250.0]"]
# The scenes run implicit by default; the explicit path at the coarse test resolution.
# 2000 substeps (16.7 us at 30 Hz, 25 us at 20 Hz): the surface rule's stiff contacts
# bind the explicit step (measured bounds 1.92e-5 s for FAST_PRESS at 10 000 N/m and
# 3.96e-5 s for FAST_FILL at 2000 N/m).
INTEGRATORS = {"implicit": [], "explicit": ["simulation.integrator=explicit", "simulation.substeps=2000"]}
# The fill's bound leaves room for fewer: 1500 substeps (33.3 us, 84 % of 3.96e-5 s), a
# quarter less of the suite's costliest run.
FILL_INTEGRATORS = {**INTEGRATORS, "explicit": [*INTEGRATORS["explicit"], "simulation.substeps=1500"]}


def voxcol(*args, **kw):
    return subprocess.run([sys.executable, "-m", "voxcol", *args], capture_output=True, text=True, **kw)


def mesh_points(stage, name, frame):
    return np.array(UsdGeom.Mesh.Get(stage, f"/World/{name}").GetPointsAttr().Get(frame), dtype=np.float64)


@pytest.fixture(scope="module", params=[pytest.param(name, marks=pytest.mark.slow) for name in sorted(INTEGRATORS)])
def press(tmp_path_factory, request):
    out = tmp_path_factory.mktemp("press")
    result = run_scene("cylinder_press", usd=out / "press.usda", frames=5,
                       overrides=FAST_PRESS + INTEGRATORS[request.param])
    assert result.world.scene.simulation["integrator"] == request.param
    return result, Usd.Stage.Open(str(out / "press.usda"))


def test_press_writes_a_valid_stage(press):
    result, stage = press
    assert result.status == "completed" and result.frames == 5
    assert validate_stage(str(result.usd_path)) == []
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 5)
    for name, body in result.world.bodies.items():
        mesh = UsdGeom.Mesh.Get(stage, f"/World/{name}")
        assert mesh, name
        assert mesh.GetPointsAttr().GetTimeSamples() == [0, 1, 2, 3, 4, 5]
        assert len(mesh_points(stage, name, 5)) == len(body.surface_vertices_np)
        assert not mesh.GetFaceVertexIndicesAttr().GetTimeSamples()
        primvars = UsdGeom.PrimvarsAPI(mesh)
        for pv in ("displacement", "contactPressure", "displayColor"):
            assert primvars.GetPrimvar(pv).GetInterpolation() == "vertex", pv
    data = stage.GetRootLayer().customLayerData
    assert data["scene"] == "cylinder_press" and len(data["scene_sha256"]) == 64
    assert "warp_version" in data and "voxcol_version" in data and data["threads"] >= 1


def test_cylinder_indents_the_tissue(press):
    result, stage = press
    tissue = result.world.bodies["tissue"]
    rest = mesh_points(stage, "tissue", 0)
    now = mesh_points(stage, "tissue", 5)
    r = np.hypot(rest[:, 0], rest[:, 1])
    top = np.isclose(rest[:, 2], 0.0, atol=1e-6)
    under = top & (r < 0.006)
    far = top & (r > 0.025)
    sink_under = (rest[under, 2] - now[under, 2]).mean()
    sink_far = np.abs(rest[far, 2] - now[far, 2]).mean()
    # The indenter went 3.0 mm past touching (its bottom at -2.98 mm at frame 5, implicit);
    # measured 3.339 mm (explicit) and 3.332 mm (implicit) under it: with the surface
    # rule's 0.2 mm contact the tissue under the decelerating indenter runs about 0.35 mm
    # ahead of it on its own momentum at frame 5 (the line rule's 5 mm standoff, 2.96 mm,
    # hid that). The band holds both paths with 0.04 mm to spare. (With one thickness
    # both ways, before the indenter's vertices took a_thickness = 0.1 mm: 3.414 and
    # 3.405 mm.)
    assert sink_under == pytest.approx(3.335e-3, abs=0.05e-3)
    assert sink_far < 0.1 * sink_under  # measured 0.086-0.087: the dent is local
    # Measured 0.722 N (explicit) and 0.749 N (implicit) at frame 5, the two paths'
    # difference; the band holds both with 3 % to spare (one thickness: 0.748, 0.774 N).
    assert 0.70 < result.metrics[-1]["press.force_on_a_z_N"] < 0.775  # the tissue pushes the indenter up
    assert tissue.positions.numpy()[:, 2].max() < 0.7e-3  # the bulge beside the indenter: measured 0.55-0.58 mm


def test_press_penetration_by_winding_number_is_zero(press):
    # Measured: no tissue vertex inside the indenter, nor indenter vertex inside the
    # tissue, in any frame, either integrator (tests/test_metrics.py shows the probe
    # reports vertices that are inside).
    result, _ = press
    for row in result.metrics:
        assert row["press.inside"] == 0 and row["press.inside_fraction"] == 0.0
        assert row["press.max_penetration_m"] == 0.0
        assert row["press.a_inside"] == 0 and row["press.a_max_penetration_m"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
def test_implant_fills_on_schedule(tmp_path, integrator):
    result = run_scene("implant_inflate", usd=tmp_path / "fill.usdc", overrides=FAST_FILL + FILL_INTEGRATORS[integrator])
    assert result.world.scene.simulation["integrator"] == integrator
    assert result.status == "completed"
    stage = Usd.Stage.Open(str(result.usd_path))
    body = result.world.bodies["expander"]
    # Volume from the USD's own points: the outer surface, by the divergence theorem,
    # less the shell wall (the cavity is what is filled).
    mesh = UsdGeom.Mesh.Get(stage, "/World/expander")
    local = {int(v): i for i, v in enumerate(body.surface_vertices_np)}
    from voxcol.lattice import cavity_triangles
    cavity = np.vectorize(local.get)(cavity_triangles(body))
    for row in result.metrics:
        frame = row["frame"]
        v = signed_volume(mesh_points(stage, "expander", frame), cavity)
        # Measured |V - target| / target from the USD, on the projection-shaped shell of
        # issue 15: at most 0.04 % from frame 2 on (explicit, 1500 substeps) and 0.33 %
        # (implicit: backward Euler lags the fill); 0.5 % holds both with 50 % to spare.
        # Frame 1, explicit: +1.28 % (194.13 ml against 191.67): the 6 mm lattice's cavity
        # is built holding 177.94 ml, not the 180 ml scheduled at t = 0, so the fill starts
        # with a pressure step, and the shell's momentum carries it past the target where
        # the one-sided fill law (no pull below p = 0) cannot stop it; it is back within
        # 0.04 % by frame 2. 1.6 % holds that overshoot with a quarter to spare. (+0.88 %
        # with one contact thickness both ways: the shell's vertices now meet the tissue's
        # triangles within a_thickness = 0.1 mm. The driver's own volume_ml is taken a step
        # earlier, before the last move.)
        tolerance = 0.016 if frame == 1 else 0.005
        assert v * 1e6 == pytest.approx(row["fill.target_ml"], rel=tolerance), frame
        # Measured: no tissue vertex inside the expander in any frame.
        assert row["pocket.inside"] == 0 and row["pocket.max_penetration_m"] == 0.0
    assert result.metrics[-1]["fill.target_ml"] == pytest.approx(250.0, rel=1e-6)


@pytest.mark.slow
def test_readme_main_command_runs(tmp_path):
    readme = (ROOT / "README.md").read_text()
    assert "voxcol run cylinder_press" in readme
    proc = voxcol("run", "cylinder_press", "--frames", "3", cwd=tmp_path)  # full resolution, 3 frames
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "cylinder_press.usdc").exists() and (tmp_path / "cylinder_press.csv").exists()
    assert "cylinder_press.usdc" in proc.stdout  # says where it wrote


def test_scenes_lists_the_bundled_scenes():
    proc = voxcol("scenes")
    assert proc.returncode == 0
    lines = proc.stdout.strip().splitlines()
    assert any(line.startswith("cylinder_press ") for line in lines)
    assert any(line.startswith("implant_inflate ") for line in lines)


@pytest.mark.slow
def test_plot_draws_the_metrics(press, tmp_path):
    pytest.importorskip("matplotlib")
    from voxcol.plot import plot_metrics

    result, _ = press  # the module's run: plotting needs metrics, not a run of its own
    out = plot_metrics(result.metrics, tmp_path / "p.png", title="press")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_readme_python_example_runs(tmp_path, monkeypatch):
    readme = (ROOT / "README.md").read_text()
    start = readme.index("```python\n") + len("```python\n")
    code = readme[start:readme.index("```", start)]
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    assert (tmp_path / "press.usdc").exists() and (tmp_path / "press.csv").exists()
