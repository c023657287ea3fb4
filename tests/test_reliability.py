"""Bad input, blow-up, interruption and reproducibility, as a user meets them."""

import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from voxcol.runner import run_scene
from voxcol.usd_writer import validate_stage

SCENE = (Path(__file__).parent / "data" / "mini.toml").read_text()

# For a run a test interrupts with SIGINT: the child starts with SIGINT at its default,
# as from a shell. A child inherits an ignored SIGINT and Python then leaves it ignored;
# the pytest worker can hold it ignored at the moment it forks (C's system() in any
# thread ignores SIGINT process-wide while its command runs: a child started then
# printed SIG_IGN here). Twice in full CI runs the interrupted run never ended, while
# the same tests passed alone.
SIGINT_AT_DEFAULT = functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL)



def voxcol(*args, cwd=None, **kw):
    return subprocess.run([sys.executable, "-m", "voxcol", *args], capture_output=True, text=True, cwd=cwd, **kw)


def scene_file(tmp_path, text=SCENE, name="mini.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def stderr_line(proc):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


BAD_INPUT = {
    "not TOML": (("frames = 4", "frames = = 4"), "", "not valid TOML"),
    "unknown key": (("frames = 4", "frams = 4"), "simulation.frams", 'did you mean "frames"'),
    "wrong type": (("frames = 4", 'frames = "four"'), "simulation.frames", "must be an integer"),
    "missing key": (('material = "hard"\n', ""), "bodies.pusher.material", "missing required key"),
    "negative stiffness": (("stiffness = 50.0", "stiffness = -50.0"), "collisions.touch.stiffness", "must be > 0"),
    "zero spacing": (("spacing = 0.005\nlayers", "spacing = 0.0\nlayers"), "bodies.block.spacing", "must be > 0"),
    "NaN": (("youngs_modulus = 2000.0", "youngs_modulus = nan"), "materials.soft.youngs_modulus", "must be finite"),
    "radius larger than the grid": (("radius = 0.005\nstiffness", "radius = 500.0\nstiffness"),
                                    "collisions.touch.radius", "larger than the voxel grid"),
    "dt above the stability limit": (("substeps = 100", "substeps = 1"), "simulation.substeps",
                                     "above the explicit stability limit"),
}


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, case):
    (old, new), key, problem = BAD_INPUT[case]
    assert old in SCENE
    path = scene_file(tmp_path, SCENE.replace(old, new))
    out = tmp_path / "out.usdc"
    out.write_bytes(b"previous run")  # an existing file at the output path stays untouched
    proc = voxcol("run", str(path), "-o", str(out), "--metrics", str(tmp_path / "m.csv"), cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    line = stderr_line(proc)
    assert str(path) in line and key in line and problem in line, line
    assert out.read_bytes() == b"previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mini.toml", "out.usdc"]


def test_missing_file_and_unwritable_output(tmp_path):
    proc = voxcol("run", str(tmp_path / "absent.toml"), cwd=tmp_path)
    assert proc.returncode == 2 and "absent.toml: file not found" in stderr_line(proc)
    path = scene_file(tmp_path)
    proc = voxcol("run", str(path), "-o", str(tmp_path / "no" / "such" / "dir.usdc"), cwd=tmp_path)
    assert proc.returncode == 2 and "does not exist" in stderr_line(proc)
    proc = voxcol("run", str(path), "-o", str(tmp_path / "frames.obj"), cwd=tmp_path)
    assert proc.returncode == 2 and ".usd, .usda or .usdc" in stderr_line(proc)
    proc = voxcol("run", str(path), "--set", "simulation.frames", cwd=tmp_path)
    assert proc.returncode == 2 and "KEY=VALUE" in stderr_line(proc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mini.toml"]


@pytest.mark.slow  # runs a scene in a new process
def test_blow_up_exits_3_and_keeps_the_frames_before(tmp_path):
    # The stability check trusts strain_limit; stretching far past it stiffens the
    # cubic law beyond what dt can carry.
    text = SCENE.replace("[materials.soft]", '[materials.soft]\nlaw = "cubic"\ncubic_coefficient = 5000.0\n'
                         "strain_limit = 0.01")
    text += """
[drivers.pull]
type = "path"
body = "block"
vertices = "top"
times = [0.0, 0.1]
displacements = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.008]]
"""
    text = text.replace("frames = 4", "frames = 30")
    path = scene_file(tmp_path, text)
    proc = voxcol("run", str(path), "-o", "blow.usda", cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    assert "blow-up in body 'block' at frame" in proc.stderr and "likely cause" in proc.stderr
    stage = Usd.Stage.Open(str(tmp_path / "blow.usda"))
    assert validate_stage(str(tmp_path / "blow.usda")) == []
    frames = int(stage.GetRootLayer().customLayerData["frames_written"])
    samples = UsdGeom.Mesh.Get(stage, "/World/block").GetPointsAttr().GetTimeSamples()
    assert samples == list(range(frames + 1)) and frames < 30
    for t in samples:
        assert np.all(np.isfinite(np.array(UsdGeom.Mesh.Get(stage, "/World/block").GetPointsAttr().Get(t))))


@pytest.mark.slow  # runs a scene in a new process
@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interruption_keeps_a_valid_usd_and_the_metrics(tmp_path, signum, code):
    path = scene_file(tmp_path, SCENE.replace("frames = 4", "frames = 100000"))
    proc = subprocess.Popen([sys.executable, "-m", "voxcol", "run", str(path), "-o", "cut.usdc", "-q"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=SIGINT_AT_DEFAULT)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".cut.usdc.tmp-*")) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)  # a few frames
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "interrupted" in err
    usd = tmp_path / "cut.usdc"
    assert validate_stage(str(usd)) == []
    stage = Usd.Stage.Open(str(usd))
    frames = int(stage.GetRootLayer().customLayerData["frames_written"])
    assert frames >= 1
    assert UsdGeom.Mesh.Get(stage, "/World/block").GetPointsAttr().GetTimeSamples() == list(range(frames + 1))
    rows = (tmp_path / "cut.csv").read_text().strip().splitlines()
    assert len(rows) == frames + 1  # header + one per frame
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.slow  # runs a scene in a new process
def test_two_runs_give_bit_identical_frames(tmp_path):
    path = scene_file(tmp_path)
    a = run_scene(path, usd=tmp_path / "a.usdc")
    b = run_scene(path, usd=tmp_path / "b.usdc")
    assert a.metrics[-1]["touch.contacts"] > 0
    sa, sb = Usd.Stage.Open(str(a.usd_path)), Usd.Stage.Open(str(b.usd_path))
    for name in ("block", "pusher"):
        pa = UsdGeom.Mesh.Get(sa, f"/World/{name}").GetPointsAttr()
        pb = UsdGeom.Mesh.Get(sb, f"/World/{name}").GetPointsAttr()
        for t in pa.GetTimeSamples():
            assert np.array_equal(np.array(pa.Get(t)), np.array(pb.Get(t))), (name, t)
    meta = sa.GetRootLayer().customLayerData
    assert meta["scene_sha256"] == sb.GetRootLayer().customLayerData["scene_sha256"]
    assert meta["device"] == "cpu" and meta["threads"] >= 1


def test_missing_cuda_device_is_one_clear_line(tmp_path):
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("this machine has a GPU")
    proc = voxcol("run", str(scene_file(tmp_path)), "--device", "cuda", cwd=tmp_path)
    assert proc.returncode == 2
    assert "simulation.device" in stderr_line(proc) and "no CUDA device" in proc.stderr
