"""``voxcol bench sweep``: the same cases run one after another and through ``voxcol
sweep`` on a LocalCluster, in one invocation, with both wall times and their ratio.

Serial: each case is one ``voxcol.sweep.run_case`` (a ``python -m voxcol run``
subprocess) with every core's threads (``simulation.threads`` = the cores), writing its
USD, CSV and picture as a sweep case does. Sweep: ``voxcol.sweep.run_sweep`` into a fresh folder, everything it does
counted (the LocalCluster's start, its build checks, its kernel warm-up, the cases,
the tables and the comparison plot). Warp's kernel cache is filled before either
side is timed. With ``repeats`` > 1 the two sides alternate and the medians are
shown. The ratio is serial over sweep: above 1, the sweep is faster.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from ..sweep import (
    case_spec, parse_grid, plan, run_case, run_sweep, scene_argument, warm_kernels, warm_report,
)


def bench_sweep(scene: str, grid_items, *, overrides=(), frames: int | None = None, workers: int | None = None,
                threads: int = 0, repeats: int = 1, log=print) -> dict:
    """Time both sides (see the module's text); returns {"serial_s", "sweep_s", "ratio", …}."""
    grid = parse_grid(grid_items)
    cores = max(1, os.cpu_count() or 1)
    serial_threads = threads or cores
    cases = plan(scene, grid, overrides=overrides, threads=serial_threads, frames=frames)
    arg = scene_argument(scene)
    log(f"bench sweep: {len(cases)} cases of {scene}, {cores} cores; serial runs {serial_threads} thread"
        f"{'s' if serial_threads > 1 else ''} each, the sweep {workers or min(cores, len(cases))} local workers")
    warm = warm_kernels(arg, cases[0].overrides, serial_threads)
    log(warm_report({"this host": warm}) + " (not counted)")
    serial_times, sweep_times, in_serial, in_sweep = [], [], {}, {}
    with tempfile.TemporaryDirectory(prefix="voxcol-bench-sweep-") as tmp:
        for rep in range(repeats):
            t0 = time.perf_counter()
            for c in cases:
                t1 = time.perf_counter()
                r = run_case(case_spec(c, Path(tmp) / f"serial-{rep}", arg, serial_threads))
                if r["status"] != "completed":
                    raise RuntimeError(f"serial run of case {c.id} exited {r['exit_code']}: {r['error']}")
                in_serial.setdefault(c.id, []).append(time.perf_counter() - t1)
            serial_times.append(time.perf_counter() - t0)
            log(f"serial {rep + 1}/{repeats}: {serial_times[-1]:.1f} s")
            t0 = time.perf_counter()
            result = run_sweep(scene, grid_items, out=Path(tmp) / f"sweep-{rep}", workers=workers, frames=frames,
                               overrides=overrides, progress=False)
            sweep_times.append(time.perf_counter() - t0)
            if result.exit_code != 0:
                bad = [r for r in result.results.values() if r["status"] != "completed"]
                raise RuntimeError(f"sweep case {bad[0]['id']} {bad[0]['status']}: {bad[0]['error']}")
            log(f"sweep  {rep + 1}/{repeats}: {sweep_times[-1]:.1f} s "
                f"({result.wall_time:.1f} s from its output folder on)")
            for r in result.results.values():
                in_sweep.setdefault(r["id"], []).append(r["wall_time_s"])  # the same case ids
    serial, swept = statistics.median(serial_times), statistics.median(sweep_times)
    log("")
    log(f"{'case':<44} {'serial [s]':>11} {'in the sweep [s]':>17}")
    for c in cases:
        log(f"{c.id:<44} {statistics.median(in_serial[c.id]):>11.1f} {statistics.median(in_sweep[c.id]):>17.1f}")
    log(f"{'all, one after another (median of ' + str(repeats) + ')':<44} {serial:>11.1f}")
    log(f"{'voxcol sweep, LocalCluster (median of ' + str(repeats) + ')':<44} {swept:>11.1f}")
    log(f"ratio serial / sweep: {serial / swept:.2f}x")
    return {"serial_s": serial, "sweep_s": swept, "ratio": serial / swept, "serial_runs": serial_times,
            "sweep_runs": sweep_times, "cases": [c.id for c in cases]}
