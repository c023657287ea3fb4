"""Sweeps on Dask: the same figures as separate runs, a failed case recorded, resuming,
an existing scheduler, and bad input refused for every case before any runs."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from voxcol.sweep import SweepError, parse_grid, plan, split_values

MINI = Path(__file__).parent / "data" / "mini.toml"
GRID = ["--grid", "collisions.touch.stiffness=50,80", "--grid", "drivers.push.times=[0.0, 0.08],[0.0, 0.05]"]


def voxcol(*args, **kw):
    return subprocess.run([sys.executable, "-m", "voxcol", *args], capture_output=True, text=True, **kw)


def one_line(proc):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_grid_values_split_outside_brackets_and_quotes():
    assert split_values('1, [0, 1],"a,b", {x = 1, y = 2}') == ["1", "[0, 1]", '"a,b"', "{x = 1, y = 2}"]
    assert parse_grid(["a.b=1,2", "c=[1, 2],[3, 4]"]) == [("a.b", ["1", "2"]), ("c", ["[1, 2]", "[3, 4]"])]
    for bad, said in ((["a.b"], "expected KEY=V1,V2"), (["a=1,,2"], "no empty"), (["a=1", "a=2"], "given twice"),
                      ([], "at least one")):
        with pytest.raises(SweepError, match=said):
            parse_grid(bad)


def test_plan_checks_every_case_and_hashes_each():
    cases = plan(str(MINI), parse_grid(GRID[1::2]), threads=1, frames=2)
    assert [c.id for c in cases] == ["000_stiffness-50_times-0.0-0.08", "001_stiffness-50_times-0.0-0.05",
                                     "002_stiffness-80_times-0.0-0.08", "003_stiffness-80_times-0.0-0.05"]
    assert cases[3].values == {"collisions.touch.stiffness": 80, "drivers.push.times": [0.0, 0.05]}
    assert cases[3].overrides[-2:] == ["collisions.touch.stiffness=80", "drivers.push.times=[0.0, 0.05]"]
    assert len({c.scene_sha256 for c in cases}) == 4 and all(c.frames == 2 for c in cases)
    # The thread count is part of a case's scene: another one is another case.
    assert plan(str(MINI), parse_grid(GRID[1::2]), threads=2, frames=2)[0].scene_sha256 != cases[0].scene_sha256


@pytest.mark.parametrize("grid,said", [
    (["simulation.substepz=1,2"], 'simulation.substepz: unknown key (did you mean "substeps"?)'),
    (["collisions.touch.stiffness=50,-1"], "collisions.touch.stiffness: must be > 0, got -1"),
    (["collisions.touch.stiffness"], "--grid: expected KEY=V1,V2,..., got 'collisions.touch.stiffness'"),
    # Checks made when the world is built, without running it: the explicit stability
    # limit (50 Hz at 2 substeps is dt = 10 ms) and the vertex rule's radius bound.
    (["simulation.substeps=100,2"], "simulation.substeps: dt=0.01 s is above the explicit stability limit"),
    (["collisions.touch.check_radius=false,true"], "collisions.touch.radius: "),
])
def test_bad_input_is_refused_before_any_case_runs(tmp_path, grid, said):
    out = tmp_path / "sweep"
    proc = voxcol("sweep", str(MINI), *sum((["--grid", g] for g in grid), []), "--out", str(out))
    assert proc.returncode == 2
    line = one_line(proc)
    assert line.startswith("voxcol: error: ") and said in line, line
    assert not out.exists()  # nothing written, not even the folder
    if "case " in line:  # a build-time refusal names the case
        assert line.endswith("_substeps-2)") or line.endswith("_check_radius-true)"), line


def test_a_case_runs_the_installed_voxcol_from_a_folder_holding_another(tmp_path):
    # A sweep started in a source checkout (the README's own example, run from the
    # repository root after `pip install .`) ran the checkout's voxcol/, which has no
    # kernels: every case failed with "No module named 'voxcol.kernels'". A decoy
    # package in the working folder stands for that checkout; the case command must
    # reach the installed voxcol, which refuses the unknown scene in one line.
    from voxcol.sweep import _run_command

    (tmp_path / "voxcol").mkdir()
    (tmp_path / "voxcol" / "__init__.py").write_text("raise ImportError('the decoy voxcol was imported')\n")
    (tmp_path / "voxcol" / "__main__.py").write_text("raise SystemExit('the decoy voxcol ran')\n")
    proc = subprocess.run(_run_command("no_such_scene", []), cwd=tmp_path, capture_output=True, text=True)
    assert "decoy" not in proc.stderr
    assert proc.returncode == 2 and "no_such_scene" in proc.stderr


def test_an_unreachable_scheduler_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "sweep"
    proc = voxcol("sweep", str(MINI), "--grid", "collisions.touch.stiffness=50,60", "--out", str(out),
                  "--scheduler", "tcp://127.0.0.1:9")  # the discard port: nothing listens
    assert proc.returncode == 2
    line = one_line(proc)
    assert line.startswith("voxcol: error: --scheduler: cannot connect to 'tcp://127.0.0.1:9'"), line
    assert not out.exists()  # no folder, no manifest


def usd_points(path):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    out = {}
    for prim in stage.GetDefaultPrim().GetChildren():
        attr = UsdGeom.Mesh(prim).GetPointsAttr()
        out[prim.GetName()] = [np.asarray(attr.Get(t)).tobytes() for t in attr.GetTimeSamples()]
    return out


def read_rows(path):
    import pandas as pd

    return pd.read_csv(path).drop(columns=["wall_time_s"])


@pytest.mark.slow  # 4 cases on a 2-worker LocalCluster and 4 separate runs: about a minute on 2 free cores
def test_sweep_on_two_workers_matches_separate_runs_and_resumes(tmp_path):
    import pandas as pd

    out = tmp_path / "sweep"
    proc = voxcol("sweep", str(MINI), *GRID, "--frames", "2", "--workers", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "4 of 4 cases completed" in proc.stdout
    cases = plan(str(MINI), parse_grid(GRID[1::2]), threads=1, frames=2)  # 2 cores / 2 workers: 1 thread a run
    manifest = json.loads((out / "manifest.json").read_text())
    assert {k: (v["scene_sha256"], v["status"]) for k, v in manifest["cases"].items()} == {
        c.id: (c.scene_sha256, "completed") for c in cases}
    # Four separate `voxcol run`s with the same overrides (thread count included), two at a time.
    separate = []
    for c in cases:
        d = tmp_path / c.id
        d.mkdir()
        separate.append(subprocess.Popen([sys.executable, "-m", "voxcol", "run", str(MINI), "-q", "-o",
                                          str(d / "run.usdc"), *sum((["--set", s] for s in c.overrides), [])]))
        if len(separate) % 2 == 0:
            assert [p.wait() for p in separate[-2:]] == [0, 0]
    workers = set()
    for c in cases:
        case_dir = out / "cases" / c.id
        assert usd_points(case_dir / f"{c.id}.usdc") == usd_points(tmp_path / c.id / "run.usdc")  # bit for bit
        pd.testing.assert_frame_equal(read_rows(case_dir / f"{c.id}.csv"), read_rows(tmp_path / c.id / "run.csv"))
        assert (case_dir / f"{c.id}.png").stat().st_size > 10_000
        workers.add(json.loads((case_dir / "result.json").read_text())["worker"])
    assert len(workers) == 2  # both workers ran cases
    results = pd.read_parquet(out / "results.parquet")
    assert len(results) == 4 * 2 and set(results["case"]) == {c.id for c in cases}
    assert pd.read_csv(out / "results.csv").shape == results.shape
    summary = pd.read_parquet(out / "summary.parquet")
    assert list(summary["status"]) == ["completed"] * 4
    # The stiffer contact carries the same load on less area (positive control: the figures differ).
    assert (summary["touch.contact_area_m2@last"][2:].to_numpy() < summary["touch.contact_area_m2@last"][:2].to_numpy()).all()
    assert (out / "comparison.png").stat().st_size > 10_000

    # Resuming: with one case's result gone (as if cut off before it ended), only that case runs again.
    stamps = {c.id: (out / "cases" / c.id / f"{c.id}.usdc").stat().st_mtime_ns for c in cases}
    (out / "cases" / cases[1].id / "result.json").unlink()
    proc = voxcol("sweep", str(MINI), *GRID, "--frames", "2", "--workers", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 of 4 cases already complete" in proc.stdout and "4 of 4 cases completed (3 already)" in proc.stdout
    after = {c.id: (out / "cases" / c.id / f"{c.id}.usdc").stat().st_mtime_ns for c in cases}
    assert [after[c.id] == stamps[c.id] for c in cases] == [True, False, True, True]
    assert usd_points(out / "cases" / cases[1].id / f"{cases[1].id}.usdc") == usd_points(tmp_path / cases[1].id / "run.usdc")


BLOW = MINI.read_text().replace(
    "[materials.soft]", '[materials.soft]\nlaw = "cubic"\ncubic_coefficient = 5000.0\nstrain_limit = 0.01'
).replace("frames = 4", "frames = 30") + """
[drivers.pull]
type = "path"
body = "block"
vertices = "top"
times = [0.0, 0.1]
displacements = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.008]]
"""


@pytest.mark.slow  # a cluster and two runs of 30 frames
def test_existing_scheduler_runs_the_cases_and_a_blow_up_is_recorded(tmp_path):
    """The test starts a scheduler and a worker on localhost; the sweep goes there. One
    case stretches a cubic material far past its strain_limit (tests/test_reliability.py:
    it blows up); the linear one finishes."""
    import pandas as pd
    from distributed import LocalCluster

    scene = tmp_path / "blow.toml"
    scene.write_text(BLOW)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as cluster:
        worker = list(cluster.scheduler.workers)[0]
        out = tmp_path / "sweep"
        proc = voxcol("sweep", str(scene), "--grid", "materials.soft.cubic_coefficient=5000.0,0.0", "--out", str(out),
                      "--scheduler", cluster.scheduler_address)
    assert proc.returncode == 1, proc.stdout + proc.stderr  # not every case completed
    summary = pd.read_parquet(out / "summary.parquet")
    assert list(summary["status"]) == ["blow-up", "completed"]
    assert "numerical blow-up in body 'block' at frame" in summary["error"][0]
    assert summary["frames"][0] < 30 and summary["frames"][1] == 30
    assert set(summary["worker"]) == {worker}  # ran on the test's cluster
    results = pd.read_parquet(out / "results.parquet")
    assert (results["status"] == "blow-up").sum() == summary["frames"][0]  # the frames before the blow-up kept


@pytest.mark.slow  # three runs, one cut off
def test_an_interrupted_sweep_resumes_without_redoing_finished_cases(tmp_path):
    out = tmp_path / "sweep"
    args = [sys.executable, "-m", "voxcol", "sweep", str(MINI), "--grid", "collisions.touch.stiffness=50,60,70",
            "--frames", "2", "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    while not list(out.glob("cases/*/result.json")) and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    done = [p.parent.name for p in out.glob("cases/*/result.json") if json.loads(p.read_text())["status"] == "completed"]
    assert 1 <= len(done) < 3
    stamps = {d: (out / "cases" / d / f"{d}.usdc").stat().st_mtime_ns for d in done}
    # The run that was cut off gets SIGTERM when its worker goes, and releases its locks.
    deadline = time.monotonic() + 60
    while list(out.glob("cases/*/*.lock")) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not list(out.glob("cases/*/*.lock"))
    again = subprocess.run(args, capture_output=True, text=True)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"{len(done)} of 3 cases already complete" in again.stdout
    assert {d: (out / "cases" / d / f"{d}.usdc").stat().st_mtime_ns for d in done} == stamps
    assert all(json.loads(p.read_text())["status"] == "completed" for p in out.glob("cases/*/result.json"))
    assert len(list(out.glob("cases/*/result.json"))) == 3


@pytest.mark.slow  # two cases run twice: about 3 min on 2 busy cores
def test_bench_sweep_times_both_sides_and_prints_the_ratio():
    from voxcol.bench.sweep import bench_sweep

    lines = []
    got = bench_sweep(str(MINI), ["collisions.touch.stiffness=50,80"], frames=2, log=lines.append)
    assert got["cases"] == ["000_stiffness-50", "001_stiffness-80"]
    assert got["serial_s"] > 0 and got["sweep_s"] > 0 and got["ratio"] == got["serial_s"] / got["sweep_s"]
    assert lines[-1] == f"ratio serial / sweep: {got['ratio']:.2f}x"
    assert any(line.startswith("000_stiffness-50 ") for line in lines)


def test_warm_up_reports_its_own_failure(tmp_path):
    """The warm-up line says when the warm-up run failed and why, instead of claiming a
    warm cache; a run that works is the control."""
    from voxcol.sweep import warm_kernels, warm_report

    ok_s, ok_err = warm_kernels(str(MINI), ["simulation.frames=1"], 1)
    assert ok_err == ""
    bad_s, bad_err = warm_kernels(str(MINI), ["simulation.dt=-1"], 1)
    assert "simulation.dt" in bad_err and bad_err.startswith("voxcol: ")
    line = warm_report({"w1": (ok_s, ok_err), "w2": (bad_s, bad_err)})
    assert "w1: warmed in" in line and "w2: warm-up failed after" in line and "simulation.dt" in line
