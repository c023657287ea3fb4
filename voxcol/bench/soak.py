"""``voxcol bench soak``: a long run of a small scene, watching for leaks.

The run goes through ``run_scene`` exactly as ``voxcol run`` does (USD crate and CSV
output, temporary files, locks) and, every ``every`` frames, reports the process's
resident memory (VmRSS of /proc/self/status), its open file descriptors
(/proc/self/fd), the output written so far and the wall time. At the end it prints
the output size per frame and a verdict on the memory.

Verdict: memory is flat when RSS grew by at most ``SLACK_MIB`` over the second half
of the run once what a run keeps by design is taken off: the metric rows
(``RunResult.metrics``, their Python size measured), pxr's in-memory index of the
saved time samples (``INDEX_BYTES`` a sample of each time-sampled attribute, counted
in the output). Open descriptors must not grow either. The USD writer holds up to
``usd_writer.AUTOSAVE_BYTES`` of unsaved frames; a run in which it has not saved by
the midpoint is still filling that buffer and proves nothing: its verdict is
"inconclusive" and fails too. Before the writer saved as it went, the stage held every
frame (RSS grew 9 kB a frame of this scene, 43 MiB over a 10 000-frame run's second
half): far above the bound.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from ..runner import run_scene
from ..scene import Scene, load_scene, validate
from ..usd_writer import AUTOSAVE_BYTES

DEFAULT_FRAMES = 10_000
DEFAULT_EVERY = 1000
MIB = 2.0**20
# [MiB] of RSS growth over the second half not explained by the kept metric rows that
# still counts as flat: allocator and interpreter noise (measured: see the README's
# soak figures), far below a leak of a frame's worth of output per frame.
SLACK_MIB = 4.0
# [bytes] pxr keeps in memory per saved time sample of an attribute (its time and
# where its value lies in the file), measured on a bare crate stage (21-50 B a sample)
# and with the UsdWriter alone, no simulation (63 B, its frame list included).
INDEX_BYTES = 64

# The tests' small scene (a stiff cylinder on a soft block fixed at the bottom), run
# implicit (dt 4 ms, 5 steps a frame) and pressed 3 mm and lifted once a second for the
# whole run, so contacts come and go all the time. The path is filled in for the run's
# length by ``default_scene``.
SCENE_TOML = """
name = "soak"
description = "a cylinder pressed 3 mm into a small soft block and lifted, once a second"
[simulation]
frame_rate = 50.0
integrator = "implicit"
substeps = 5
[materials.soft]
youngs_modulus = 2000.0
poisson_ratio = 0.45
viscosity = 0.05
[materials.hard]
youngs_modulus = 20000.0
poisson_ratio = 0.45
[bodies.block]
shape = "slab"
size = [0.03, 0.03, 0.01]
spacing = 0.005
layers = [{ thickness = 0.01, material = "soft" }]
fix = ["bottom"]
[bodies.pusher]
shape = "cylinder"
radius = 0.006
height = 0.01
spacing = 0.005
material = "hard"
center = [0.0, 0.0, 0.0105]
[drivers.push]
type = "path"
body = "pusher"
vertices = "top"
[collisions.touch]
body_a = "pusher"
body_b = "block"
# the radius is below the "line" bound of the pusher's mapped faces (6.06 mm, README:
# the radius rule), kept as it was: a small fast scene, not a slip-through test
check_radius = false
radius = 0.005
stiffness = 50.0
[output]
pressure_color_max = 500.0
displacement_color_max = 0.003
"""
PERIOD = 1.0  # [s] of one press and lift
DEPTH = 0.003  # [m]


def default_scene(frames: int) -> Scene:
    """The soak scene with its press repeated over ``frames`` frames."""
    import tomllib

    raw = tomllib.loads(SCENE_TOML)
    cycles = math.ceil(frames / raw["simulation"]["frame_rate"] / PERIOD) + 1
    times, disp = [], []
    for k in range(cycles):
        times += [k * PERIOD, (k + 0.5) * PERIOD]
        disp += [[0.0, 0.0, 0.0], [0.0, 0.0, -DEPTH]]
    raw["drivers"]["push"].update(times=times, displacements=disp)
    return validate(raw, "voxcol.bench.soak", default_name="soak")


def rss_mib() -> float:
    """Resident memory of this process [MiB] (VmRSS)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_handles() -> int:
    """Open file descriptors of this process, without the one that lists them."""
    return len(os.listdir("/proc/self/fd")) - 1


def row_bytes(row: dict) -> int:
    """Python size of a metrics row [bytes]: the dict and its values (the column names
    are shared between rows)."""
    return sys.getsizeof(row) + sum(sys.getsizeof(v) for v in row.values())


@dataclass
class Sample:
    frame: int
    wall_s: float
    rss_mib: float
    usd_bytes: int  # saved to the temporary USD so far
    csv_bytes: int
    handles: int


@dataclass
class SoakResult:
    frames: int
    samples: list[Sample]
    usd_bytes: int  # final files
    csv_bytes: int
    rows_mib: float  # Python size of the metric rows of the second half
    index_mib: float  # pxr's index of the second half's time samples (INDEX_BYTES each)
    autosaved_by_mid: bool
    growth_mib: float  # RSS end minus middle
    allowed_mib: float
    wall_s: float
    status: str

    @property
    def flat(self) -> bool:
        handles_flat = self.samples[-1].handles <= self.samples[0].handles
        return (self.autosaved_by_mid and self.growth_mib <= self.allowed_mib and handles_flat
                and self.status == "completed")


def time_sampled_attributes(path: Path) -> int:
    """How many attributes of the USD file at ``path`` have time samples."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    return sum(1 for prim in stage.Traverse() for a in prim.GetAttributes() if a.GetNumTimeSamples() > 0)


def _size(directory: Path, prefix: str) -> int:
    return sum(p.stat().st_size for p in directory.glob(prefix + "*"))


def soak(scene: str | Path | None = None, frames: int = DEFAULT_FRAMES, every: int = DEFAULT_EVERY,
         device: str = "cpu", out=print) -> SoakResult:
    """Run ``scene`` (a scene file or bundled name; None: the soak scene) for ``frames``
    frames into a temporary folder, print a line every ``every`` frames and a verdict."""
    sc = default_scene(frames) if scene is None else load_scene(scene)
    samples: list[Sample] = []
    mid = frames // 2
    with tempfile.TemporaryDirectory(prefix="voxcol-soak-") as tmp:
        d = Path(tmp)
        usd, csv = d / "soak.usdc", d / "soak.csv"
        out(f"soak: {sc.name}, {frames} frames, output in {d}")
        out(f"{'frame':>7} {'wall [s]':>9} {'RSS [MiB]':>10} {'USD saved [MiB]':>16} {'CSV [KiB]':>10} "
            f"{'handles':>8}")
        start = time.perf_counter()
        first_usd = []

        def on_frame(row):
            f = row["frame"]
            if f == 1 or f % every == 0 or f in (mid, frames):
                s = Sample(f, time.perf_counter() - start, rss_mib(), _size(d, ".soak.usdc.tmp-"),
                           _size(d, ".soak.csv.tmp-"), open_handles())
                if not first_usd:
                    first_usd.append(s.usd_bytes)
                samples.append(s)
                out(f"{s.frame:>7} {s.wall_s:>9.1f} {s.rss_mib:>10.1f} {s.usd_bytes / MIB:>16.2f} "
                    f"{s.csv_bytes / 1024:>10.1f} {s.handles:>8}")

        result = run_scene(sc, usd=usd, metrics=csv, frames=frames, device=device, on_frame=on_frame)
        wall = time.perf_counter() - start
        usd_bytes = usd.stat().st_size
        csv_bytes = csv.stat().st_size
        sampled = time_sampled_attributes(usd)
    at_mid = next(s for s in samples if s.frame >= mid)
    rows_mib = sum(row_bytes(r) for r in result.metrics[at_mid.frame:]) / MIB
    index_mib = sampled * (samples[-1].frame - at_mid.frame) * INDEX_BYTES / MIB
    autosaved = at_mid.usd_bytes > first_usd[0]
    allowed = SLACK_MIB + rows_mib + index_mib
    res = SoakResult(result.frames, samples, usd_bytes, csv_bytes, rows_mib, index_mib, autosaved,
                     samples[-1].rss_mib - at_mid.rss_mib, allowed, wall, result.status)
    n = max(1, res.frames)
    out(f"output: USD {usd_bytes / MIB:.1f} MiB ({usd_bytes / n:.0f} bytes/frame), "
        f"CSV {csv_bytes / 1024:.0f} KiB ({csv_bytes / n:.0f} bytes/frame); wall time {wall:.0f} s "
        f"({wall / n * 1e3:.1f} ms/frame); status {result.status}")
    out(f"RSS: {samples[0].rss_mib:.1f} MiB at frame {samples[0].frame}, {at_mid.rss_mib:.1f} at frame "
        f"{at_mid.frame}, {samples[-1].rss_mib:.1f} at frame {samples[-1].frame}; open handles "
        f"{samples[0].handles} -> {samples[-1].handles}")
    why = (f"RSS grew {res.growth_mib:.1f} MiB over the second half, allowed {allowed:.1f} = {SLACK_MIB:g} slack + "
           f"{rows_mib:.1f} for the metric rows kept + {index_mib:.1f} for pxr's index of {sampled} sampled "
           "attributes")
    if not autosaved:
        need = 2 * math.ceil(AUTOSAVE_BYTES / max(1.0, usd_bytes / n))
        why = (f"the USD writer had not saved by frame {at_mid.frame} (it saves every {AUTOSAVE_BYTES / MIB:g} MiB "
               f"of frames), so its buffer was still filling; run at least {need} frames of this scene; " + why)
    verdict = "memory flat" if res.flat else "NOT FLAT" if autosaved else "INCONCLUSIVE"
    out(f"verdict: {verdict} — " + why
        + ("" if samples[-1].handles <= samples[0].handles else "; open handles grew")
        + ("" if result.status == "completed" else f"; the run ended {result.status}"))
    return res
