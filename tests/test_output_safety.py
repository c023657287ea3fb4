"""Output that cannot be written, and two runs on one output, as a user meets them.

Writes fail for real: the child process runs under RLIMIT_FSIZE with SIGXFSZ ignored,
so a write past the limit fails with EFBIG ("File too large") in pxr's crate writer or
in the CSV, as a full disk does with ENOSPC; nothing is mocked.
"""

import functools
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from voxcol.usd_writer import validate_stage

SCENE = (Path(__file__).parent / "data" / "mini.toml").read_text()

# A run a test interrupts with SIGINT starts with it at its default (why: test_reliability.py).
SIGINT_AT_DEFAULT = functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL)


def limit_file_size(nbytes):
    def child():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of being killed
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return child


def voxcol(*args, cwd, file_limit=None, **kw):
    return subprocess.run([sys.executable, "-m", "voxcol", *args], capture_output=True, text=True, cwd=cwd,
                          preexec_fn=None if file_limit is None else limit_file_size(file_limit), **kw)


def one_line(proc):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def leftovers(directory):
    return sorted(n for n in os.listdir(directory) if ".tmp-" in n or n.endswith(".lock"))


@pytest.fixture
def previous(tmp_path, device):
    """A scene, and a complete earlier run of it at out.usdc / out.csv (which also
    fills Warp's kernel cache, so the limited runs below write nothing else big)."""
    scene = tmp_path / "mini.toml"
    scene.write_text(SCENE)
    proc = voxcol("run", str(scene), "-o", "out.usdc", "--frames", "2", "--device", device, "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    files = {n: (tmp_path / n).read_bytes() for n in ("out.usdc", "out.csv")}
    # Positive control of the limit: 30 kB is above these two files (24 kB at most,
    # measured) and so above the USD's first save (the stage without frames), and
    # below what the runs below write.
    assert max(len(b) for b in files.values()) < LIMIT
    return scene, files


LIMIT = 30_000  # [bytes] per file

# 30 frames: the USD (~6 kB a frame) passes 30 kB only when it is saved at the end,
# the CSV (~220 B a frame) stays below it. 300 frames: the streamed CSV passes 30 kB
# mid-run, near frame 140 (the USD is still in memory, below its 16 MiB autosave).
@pytest.mark.parametrize("frames,failing", [(30, "USD output"), (300, "metrics")])
def test_full_disk_keeps_the_previous_files_and_says_which_path(previous, tmp_path, device, frames, failing):
    scene, files = previous
    proc = voxcol("run", str(scene), "-o", "out.usdc", "--frames", str(frames), "--device", device, "-q",
                  cwd=tmp_path, file_limit=LIMIT)
    assert proc.returncode == 2, proc.stderr
    line = one_line(proc)
    target = tmp_path / ("out.usdc" if failing == "USD output" else "out.csv")
    assert line.startswith(f"voxcol: error: cannot write {failing} {str(target)!r}: ") and line.endswith("File too large")
    for name, data in files.items():
        assert (tmp_path / name).read_bytes() == data, name
    assert leftovers(tmp_path) == []


def test_writer_autosave_that_fails_mid_run_removes_its_temporary(tmp_path):
    # The UsdWriter's own periodic save (crate only) failing between frames.
    code = textwrap.dedent(f"""
        import os, resource, signal, sys
        import warp as wp
        wp.config.log_level = wp.LOG_WARNING
        from voxcol import Body, Material
        from voxcol.usd_writer import OutputError, UsdWriter
        import numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from conftest import hex_grid
        v, c = hex_grid((8, 8, 8), 0.01)
        body = Body.from_hex_mesh(v, c, Material(), spacing=0.01, name="block", device="cpu")
        w = UsdWriter({str(tmp_path / "w.usdc")!r}, [body], frame_rate=30.0, autosave_bytes=50_000)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
        x = body.rest_positions.numpy()
        try:
            for f in range(1000):
                w.write_frame(f, {{"block": x + 1e-4 * f}})
        except OutputError as e:
            print(f, os.path.getsize(w.temp_path) if os.path.exists(w.temp_path) else -1, e)
    """)
    (tmp_path / "w.usdc").write_bytes(b"previous run")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    frame, temp_size, message = proc.stdout.strip().split(" ", 2)
    # 386 surface points x 44 bytes: an autosave every 3 frames, so the 200 kB limit
    # is met by a save well inside the 1000 frames, and the temp file is then gone.
    assert 3 < int(frame) < 100 and temp_size == "-1"
    assert message.startswith(f"cannot write USD output {str(tmp_path / 'w.usdc')!r}: ")
    assert message.endswith("File too large")
    assert (tmp_path / "w.usdc").read_bytes() == b"previous run"
    assert leftovers(tmp_path) == []


def test_autosave_keeps_the_samples_and_bounds_what_is_unsaved(device, tmp_path, block):
    from voxcol.usd_writer import UsdWriter

    body = block((6, 6, 6), 0.01, name="block", device=device)
    x0 = body.rest_positions.numpy()
    frames = [x0 + 1e-4 * f * np.arange(len(x0))[:, None] for f in range(40)]
    sizes = {}
    for autosave in (None, 30_000):
        w = UsdWriter(tmp_path / f"a{autosave}.usdc", [body], frame_rate=30.0, autosave_bytes=autosave)
        first = os.path.getsize(w.temp_path)
        for f, x in enumerate(frames):
            w.write_frame(f, {"block": x})
        sizes[autosave] = os.path.getsize(w.temp_path) - first
        w.close()
    # Without autosave nothing reaches the temporary file before close (the positive
    # control). With it, a frame is 44 bytes a surface point (9.6 kB for these 218),
    # so at most the last 4 frames are unsaved: the points of the other 36 (12 bytes a
    # point, different in every frame, so crate cannot share them) are on disk
    # (measured 294 kB in all; zero pressures and the like are stored once).
    surface = len(body.surface_vertices_np)
    assert sizes[None] == 0
    assert sizes[30_000] >= (40 - 30_000 // (44 * surface) - 1) * surface * 12
    a, b = (Usd.Stage.Open(str(tmp_path / f"a{s}.usdc")) for s in (None, 30_000))
    pa, pb = (UsdGeom.Mesh.Get(s, "/World/block").GetPointsAttr() for s in (a, b))
    assert pa.GetTimeSamples() == pb.GetTimeSamples() == list(range(40))
    for t in range(40):
        assert np.array_equal(np.array(pa.Get(t)), np.array(pb.Get(t))), t
    assert validate_stage(tmp_path / "a30000.usdc") == []


def wait_for(path, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def test_second_run_on_the_same_output_fails_at_once(previous, tmp_path, device):
    scene, _ = previous
    first = subprocess.Popen([sys.executable, "-m", "voxcol", "run", str(scene), "-o", "out.usdc", "--frames",
                              "100000", "--device", device, "-q"], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, preexec_fn=SIGINT_AT_DEFAULT)
    try:
        wait_for(tmp_path / f".out.csv.tmp-{first.pid}", first)  # its outputs are locked and open
        assert (tmp_path / "out.usdc.lock").read_text().strip() == str(first.pid)
        start = time.monotonic()
        second = voxcol("run", str(scene), "-o", "out.usdc", "--frames", "1", "--device", device, cwd=tmp_path)
        took = time.monotonic() - start
        assert second.returncode == 2, second.stderr
        assert one_line(second) == (f"voxcol: error: cannot write USD output {str(tmp_path / 'out.usdc')!r}: "
                                    f"another voxcol run (pid {first.pid}) is writing it (it holds "
                                    f"{str(tmp_path / 'out.usdc.lock')!r}); wait for it to end or choose another path")
        # At once, not when the first run ends (its 100 000 frames take about an hour):
        # measured 2 s here (interpreter and Warp start-up); 60 s allows a loaded machine.
        assert took < 60
        # The other output alone is locked as well (a second run with its own USD).
        third = voxcol("run", str(scene), "-o", "other.usdc", "--metrics", "out.csv", "--frames", "1",
                       "--device", device, cwd=tmp_path)
        assert third.returncode == 2 and "cannot write metrics" in one_line(third) and "out.csv" in third.stderr
        assert not (tmp_path / "other.usdc").exists()
    finally:
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=60)
    assert first.returncode == 130, err
    # The first run's files are whole and its own; the locks are gone with it.
    assert validate_stage(str(tmp_path / "out.usdc")) == []
    stage = Usd.Stage.Open(str(tmp_path / "out.usdc"))
    frames = int(stage.GetRootLayer().customLayerData["frames_written"])
    assert frames >= 1
    assert len((tmp_path / "out.csv").read_text().strip().splitlines()) == frames + 1
    assert leftovers(tmp_path) == []
    again = voxcol("run", str(scene), "-o", "out.usdc", "--frames", "1", "--device", device, "-q", cwd=tmp_path)
    assert again.returncode == 0, again.stderr


def test_lock_of_a_killed_run_does_not_block_the_next(previous, tmp_path, device):
    scene, _ = previous
    first = subprocess.Popen([sys.executable, "-m", "voxcol", "run", str(scene), "-o", "out.usdc", "--frames",
                              "100000", "--device", device, "-q"], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, preexec_fn=SIGINT_AT_DEFAULT)
    wait_for(tmp_path / f".out.csv.tmp-{first.pid}", first)
    first.kill()
    first.communicate(timeout=60)
    assert (tmp_path / "out.usdc.lock").exists()  # left behind, but no longer locked
    proc = voxcol("run", str(scene), "-o", "out.usdc", "--frames", "1", "--device", device, "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not (tmp_path / "out.usdc.lock").exists() and not (tmp_path / "out.csv.lock").exists()
