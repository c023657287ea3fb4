"""Sweeps: one scene over a grid of scene keys, each case one ``voxcol run``, on Dask.

``voxcol sweep SCENE --grid KEY=V1,V2,… [--grid …]`` makes the cartesian product of the
grids (the keys are ``--set``'s dotted paths, the values TOML), checks every case's
scene before any runs (a refused case ends the sweep with exit status 2, one line),
and runs each case as its own ``python -m voxcol run`` subprocess on a Dask
distributed cluster: a ``LocalCluster`` of spawned worker processes sized to this
machine's cores by default, or an existing cluster (``--scheduler ADDRESS``). A case
in a subprocess is a separate run by construction (the same USD, bit for bit, as the
same ``voxcol run`` with the same thread count), and Warp is never initialised in a
forked process: the Dask workers themselves never initialise it. Before the cases
start, one worker per host runs a one-frame case to fill Warp's kernel cache (on disk,
shared by the workers of a host), so the cases do not compile the kernels side by side.

Layout of the output folder::

    manifest.json               the sweep: scene, grid, and per case its overrides,
                                scene sha256 (Scene.content_hash) and status
    cases/<id>/<id>.usdc, .csv, .png, run.log, result.json
    results.parquet, .csv       one row per case and frame: the case, its grid values,
                                its status, then the run's metrics columns
    summary.parquet, .csv       one row per case: status, error, wall time and the
                                planning metrics (see voxcol.planning), last frame
                                (``@last``) or over the frames (``@max``)
    comparison.png              the planning metrics across the cases

A case is complete when its ``result.json`` says so with the same scene sha256 and
every frame, and its USD and CSV exist; re-running a sweep skips complete cases, so an
interrupted sweep resumes. A failed case (blow-up, error) is recorded with its error
and does not stop the others; it is run again by the next sweep. The output folder
must be on a filesystem the workers share (always so for a LocalCluster).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .scene import bundled_scenes, load_scene, parse_override, resolve
from .schema import SceneError

# Summary columns: (metric column suffix, how it is reduced over the frames).
PLANNING_SUMMARY = (
    (".projection_change_m", "last"), (".projection_change_m", "max"), (".displaced_volume_ml", "last"),
    (".max_skin_stretch", "max"), (".peak_contact_pressure_Pa", "max"), (".p95_contact_pressure_Pa", "last"),
    (".mean_contact_pressure_Pa", "last"),
    (".contact_area_m2", "last"), (".volume_ml", "last"), (".pressure_Pa", "last"), (".max_penetration_m", "max"),
)
STATUS_BY_EXIT = {0: "completed", 2: "refused", 3: "blow-up", 130: "interrupted", 143: "interrupted"}


class SweepError(ValueError):
    """Bad sweep input (a grid that does not parse, an unusable output folder): one line."""


@dataclass
class Case:
    """One point of the grid."""

    id: str
    values: dict  # {dotted key: value}
    overrides: list[str]  # every --set the run gets, the grid's last
    scene_sha256: str
    frames: int


@dataclass
class SweepResult:
    out: Path
    cases: list[Case]
    results: dict  # case id -> result dict (result.json)
    skipped: list[str] = field(default_factory=list)  # complete before this sweep
    wall_time: float = 0.0  # [s]
    exit_code: int = 0


def split_values(text: str) -> list[str]:
    """Split at the commas outside brackets and quotes: ``1,[0, 1],"a,b"`` is three values."""
    parts, depth, quote, start = [], 0, None, 0
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid(items) -> list[tuple[str, list[str]]]:
    """[(dotted key, [value text, …])] from ``KEY=V1,V2,…`` strings; SweepError if bad."""
    grid, seen = [], set()
    for item in items:
        if "=" not in item:
            raise SweepError(f"--grid: expected KEY=V1,V2,..., got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        values = split_values(text)
        if not key or not all(values):
            raise SweepError(f"--grid: expected KEY=V1,V2,... with no empty key or value, got {item!r}")
        if key in seen:
            raise SweepError(f"--grid: {key} is given twice")
        seen.add(key)
        grid.append((key, values))
    if not grid:
        raise SweepError("--grid: give at least one KEY=V1,V2,...")
    return grid


def _label(value: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", value).strip("-")[:24] or "v"


def plan(scene: str, grid, *, overrides=(), threads: int = 1, frames: int | None = None,
         device: str | None = None) -> list[Case]:
    """The cases of the grid, every one's scene loaded and checked (SceneError at the
    first refused). Each case's overrides: ``overrides``, the frames, device and thread
    count, then its grid values."""
    common = list(overrides) + [f"simulation.threads={threads}"]
    if frames is not None:
        common.append(f"simulation.frames={frames}")
    if device is not None:
        common.append(f"simulation.device={json.dumps(device)}")
    cases = []
    for i, combo in enumerate(itertools.product(*[values for _, values in grid])):
        sets = [f"{key}={value}" for (key, _), value in zip(grid, combo)]
        s = load_scene(scene, common + sets)
        values = {key: parse_override(item)[1] for (key, _), item in zip(grid, sets)}
        name = "_".join(f"{key.rsplit('.', 1)[-1]}-{_label(v)}" for (key, _), v in zip(grid, combo))
        cases.append(Case(f"{i:03d}_{name}", values, common + sets, s.content_hash, s.simulation["frames"]))
    return cases


def check_builds(scene: str, cases: list[Case]) -> None:
    """Build every case's world on the CPU, without running it, so that the checks made
    at build time (the explicit stability limit, a radius the contact rule refuses, a
    mesh that cannot be read or meshed, a vertex set or region that holds nothing) refuse
    the sweep before any case runs: SceneError naming the first refused case. A case's
    device is not checked here (a cluster's GPU workers have what this machine may not)."""
    import gc

    for c in cases:
        s = load_scene(scene, c.overrides)
        try:
            s.build("cpu")
        except SceneError as e:
            raise SceneError(e.source, e.key, f"{e.problem} (case {c.id})") from None
        gc.collect()  # one case's world at a time


def scene_argument(scene: str) -> str:
    """What the workers are given: a bundled scene's name, else the file's absolute path."""
    return scene if scene in bundled_scenes() else str(resolve(scene).resolve())


# -- on the workers ------------------------------------------------------------------

def _run_command(scene: str, overrides, *extra) -> list[str]:
    # -P: ``-m`` would put the working folder first on sys.path, so a sweep started in a
    # source checkout ran that folder's voxcol/ (without its kernels) instead of the
    # installed package.
    cmd = [sys.executable, "-P", "-m", "voxcol", "run", scene, "-q", *extra]
    for item in overrides:
        cmd += ["--set", item]
    return cmd


def _child_env(threads: int) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # numpy's BLAS: no oversubscription
        env[var] = str(threads)
    return env


def _die_with_parent():  # pragma: no cover - runs in the child between fork and exec
    """The run gets SIGTERM (and ends as an interrupted run) if its worker dies."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def warm_kernels(scene: str, overrides, threads: int) -> tuple[float, str]:
    """Run one frame of a case in a subprocess, in a temporary folder, so that Warp's
    kernel cache holds every kernel the cases need. Returns its wall time [s] and its
    error line ("" when it ran): a failed warm-up leaves each case to compile for itself,
    and to fail with its own error if the warm-up's cause is in every case."""
    import tempfile

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="voxcol-warm-") as tmp:
        proc = subprocess.run(_run_command(scene, overrides, "--frames", "1", "-o", str(Path(tmp) / "warm.usdc")),
                              capture_output=True, text=True, env=_child_env(threads), preexec_fn=_die_with_parent)
    return time.perf_counter() - t0, _error_line(proc)


def warm_report(warmed: dict) -> str:
    """One line for the log from ``{host or worker: warm_kernels(...)}``."""
    return "kernel cache " + ", ".join(
        f"{w}: warmed in {t:.1f} s" if not err else f"{w}: warm-up failed after {t:.1f} s ({err})"
        for w, (t, err) in warmed.items())


def _error_line(proc: subprocess.CompletedProcess) -> str:
    """The line that says why a ``voxcol`` subprocess failed ("" when it exited 0):
    its own one-line error when it printed one, else its last line of stderr."""
    if proc.returncode == 0:
        return ""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    said = [line for line in lines if line.startswith("voxcol: ")]
    return said[0] if said else (lines[-1] if lines else f"exit {proc.returncode}")


def _csv_frames(path: Path) -> int:
    try:
        with open(path) as f:
            return max(0, sum(1 for line in f if line.strip()) - 1)
    except OSError:
        return 0


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


def case_spec(case: Case, folder: Path, scene: str, threads: int) -> dict:
    """What ``run_case`` is given for ``case``: its run goes into ``folder``/its id."""
    return {"id": case.id, "dir": str((Path(folder) / case.id).resolve()), "scene": scene,
            "overrides": case.overrides, "scene_sha256": case.scene_sha256, "threads": threads}


def run_case(spec: dict) -> dict:
    """One case: ``python -m voxcol run`` into its folder; writes and returns its result."""
    case_dir = Path(spec["dir"])
    case_dir.mkdir(parents=True, exist_ok=True)
    cid = spec["id"]
    usd, csv, png = (case_dir / f"{cid}{ext}" for ext in (".usdc", ".csv", ".png"))
    cmd = _run_command(spec["scene"], spec["overrides"], "-o", str(usd), "--metrics", str(csv), "--render", str(png))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_child_env(spec["threads"]),
                          preexec_fn=_die_with_parent)
    wall = time.perf_counter() - t0
    (case_dir / "run.log").write_text(f"$ {' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
    error = _error_line(proc)
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = ""
    import platform

    result = {"id": cid, "status": STATUS_BY_EXIT.get(proc.returncode, "failed"), "exit_code": proc.returncode,
              "error": error, "wall_time_s": wall, "frames": _csv_frames(csv), "scene_sha256": spec["scene_sha256"],
              "worker": worker, "host": platform.node(), "threads": spec["threads"], "usd": str(usd),
              "csv": str(csv), "png": str(png) if png.exists() else ""}
    _write_json(case_dir / "result.json", result)
    return result


# -- on the client -------------------------------------------------------------------

def case_complete(out: Path, case: Case) -> dict | None:
    """The case's result when it is complete (see the module's text), else None."""
    d = out / "cases" / case.id
    try:
        result = json.loads((d / "result.json").read_text())
    except (OSError, ValueError):
        return None
    ok = (result.get("status") == "completed" and result.get("scene_sha256") == case.scene_sha256
          and result.get("frames") == case.frames and (d / f"{case.id}.usdc").is_file()
          and _csv_frames(d / f"{case.id}.csv") == case.frames)
    return result if ok else None


def _hosts_once(client) -> list[str]:
    """One worker address per host."""
    chosen = {}
    for address, info in sorted(client.scheduler_info(n_workers=-1)["workers"].items()):
        chosen.setdefault(info.get("host", address), address)
    return list(chosen.values())


def _manifest(out: Path, scene: str, grid, cases: list[Case], results: dict) -> None:
    _write_json(out / "manifest.json", {
        "scene": scene, "grid": [{"key": k, "values": v} for k, v in grid],
        "cases": {c.id: {"values": c.values, "overrides": c.overrides, "scene_sha256": c.scene_sha256,
                         "frames": c.frames, "status": results.get(c.id, {}).get("status", "pending"),
                         "error": results.get(c.id, {}).get("error", "")} for c in cases}})


def run_sweep(scene: str, grid_items, *, out: str | Path = "sweep", scheduler: str | None = None,
              workers: int | None = None, threads: int | None = None, frames: int | None = None,
              device: str | None = None, overrides=(), progress: bool = True, log=None,
              check: bool = True) -> SweepResult:
    """Run the sweep (see the module's text). Raises SweepError or SceneError for bad
    input before any case runs (``check``: every case's world built once, see
    ``check_builds``); ``log`` (a callable) gets one line per event."""
    log = log or (lambda line: None)
    grid = parse_grid(grid_items)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out: {str(out)!r} is not a folder")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers: must be a positive integer, got {workers}")
    if threads is not None and threads < 1:
        raise SweepError(f"--threads: must be a positive integer, got {threads}")
    if scheduler and workers is not None:
        raise SweepError("--workers: sizes the local cluster only; an existing cluster (--scheduler) has its own")
    cores = max(1, os.cpu_count() or 1)
    n_combos = math.prod(len(v) for _, v in grid)
    if scheduler:
        threads = threads or 1  # each of a worker's task threads runs one case
    else:
        workers = workers or min(cores, n_combos)
        threads = threads or max(1, cores // workers)
    cases = plan(scene, grid, overrides=overrides, threads=threads, frames=frames, device=device)
    if check:
        check_builds(scene, cases)
    # An existing cluster is reached before anything is written: an unreachable one
    # leaves no output folder and no manifest.
    client = connect(scheduler) if scheduler else None
    try:
        return _run(scene, grid, cases, out, client, scheduler, workers, threads, progress, log)
    finally:
        if client is not None:
            client.close()


def connect(scheduler: str):
    """A distributed Client of the cluster at ``scheduler``; SweepError if it cannot be reached."""
    from distributed import Client

    try:
        return Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as e:
        raise SweepError(f"--scheduler: cannot connect to {scheduler!r}: {e}") from None


def _run(scene, grid, cases, out, client, scheduler, workers, threads, progress, log) -> SweepResult:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SweepError(f"--out: cannot create {str(out)!r}: {e.strerror or e}") from None
    start = time.perf_counter()
    results, skipped = {}, []
    for c in cases:
        done = case_complete(out, c)
        if done is not None:
            results[c.id] = done
            skipped.append(c.id)
    todo = [c for c in cases if c.id not in results]
    _manifest(out, scene, grid, cases, results)
    if skipped:
        log(f"{len(skipped)} of {len(cases)} cases already complete (same scene sha256), skipped")
    if todo:
        _dispatch(todo, scene, out, grid, cases, results, client, scheduler, workers, threads, progress, log)
    write_tables(out, cases, results, grid)
    wall = time.perf_counter() - start
    code = 1 if any(r["status"] != "completed" for r in results.values()) else 0
    return SweepResult(out, cases, results, skipped, wall, code)


def _dispatch(todo, scene, out, grid, cases, results, client, scheduler, workers, threads, progress, log) -> None:
    from distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    arg = scene_argument(scene)
    cluster = None
    try:
        if client is None:
            # Spawned worker processes (distributed's default start method), one task
            # thread each: a worker runs one case at a time, with ``threads`` threads.
            import logging

            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
        log(f"{len(todo)} cases on {'cluster ' + scheduler if scheduler else f'{workers} local workers'}, "
            f"{threads} thread{'s' if threads > 1 else ''} a run")
        hosts = _hosts_once(client)
        warmed = client.run(warm_kernels, arg, todo[0].overrides, threads, workers=hosts)
        log(warm_report(warmed))
        specs = [case_spec(c, out / "cases", arg, threads) for c in todo]
        futures = client.map(run_case, specs, key=[f"voxcol-case-{s['id']}-{time.time_ns()}" for s in specs],
                             pure=False)
        started, n_before = time.perf_counter(), len(results)
        bar = tqdm(total=len(todo), unit="case", desc="sweep", disable=not progress, file=sys.stderr,
                   dynamic_ncols=True)
        try:
            for fut in as_completed(futures):
                try:
                    r = fut.result()
                except Exception as e:  # the worker itself failed: recorded like a failed run
                    cid = todo[futures.index(fut)].id
                    r = {"id": cid, "status": "failed", "exit_code": None, "error": f"{type(e).__name__}: {e}",
                         "frames": 0}
                results[r["id"]] = r
                _manifest(out, scene, grid, cases, results)
                bar.update(1)
                done, elapsed = len(results) - n_before, time.perf_counter() - started  # bar.n stays 0 when disabled
                left = elapsed / done * (len(todo) - done)
                line = (f"{r['id']}: {r['status']}" + (f" ({r['error']})" if r["error"] else "")
                        + f" [{done}/{len(todo)} done, about {left:.0f} s left]")
                if progress:
                    bar.write(line, file=sys.stderr)
                log(line)
        finally:
            bar.close()
            for fut in futures:
                fut.cancel()
        if cluster is not None:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


def write_tables(out: Path, cases: list[Case], results: dict, grid) -> None:
    """results.parquet/.csv, summary.parquet/.csv and comparison.png (see the module's text)."""
    import pandas as pd

    keys = [k for k, _ in grid]
    frames, summary = [], []
    for c in cases:
        r = results.get(c.id)
        if r is None:
            continue
        # An array or table value goes in as its JSON text: a table cell holds one scalar.
        head = {"case": c.id, **{k: c.values[k] if isinstance(c.values[k], (bool, int, float, str))
                                 else json.dumps(c.values[k]) for k in keys}, "status": r["status"]}
        csv = out / "cases" / c.id / f"{c.id}.csv"
        rows = pd.read_csv(csv) if _csv_frames(csv) else pd.DataFrame({"frame": [math.nan]})
        for i, (k, v) in enumerate(head.items()):
            rows.insert(i, k, [v] * len(rows))
        frames.append(rows)
        s = dict(head, error=r.get("error", ""), exit_code=r.get("exit_code"), frames=r.get("frames", 0),
                 wall_time_s=r.get("wall_time_s", math.nan), worker=r.get("worker", ""))
        for suffix, how in PLANNING_SUMMARY:
            for col in rows.columns:
                if col.endswith(suffix):
                    series = pd.to_numeric(rows[col], errors="coerce")
                    s[f"{col}@{how}"] = (series.iloc[-1] if how == "last" else series.max()) if len(series) else math.nan
        summary.append(s)
    if not frames:
        return
    table = pd.concat(frames, ignore_index=True)
    for name, df in (("results", table), ("summary", pd.DataFrame(summary))):
        df.to_parquet(out / f"{name}.parquet", index=False)
        df.to_csv(out / f"{name}.csv", index=False)
    plot_comparison(pd.DataFrame(summary), keys, out / "comparison.png")


def plot_comparison(summary, keys: list[str], path: Path) -> Path:
    """One panel per planning metric: against the first grid key, a line per value of the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [c for c in summary.columns if "@" in c and summary[c].notna().any()]
    n = max(1, len(metrics))
    cols = min(3, n)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4.6 * cols, 3.3 * ((n + cols - 1) // cols)),
                             squeeze=False)
    x_key, others = keys[0], keys[1:]
    groups = summary.groupby(others, sort=True) if others else [((), summary)]
    scale = {"_m@": (1e3, "mm", "_m"), "_m2@": (1e4, "cm²", "_m2")}
    for ax, col in zip(axes.ravel(), metrics):
        factor, unit, strip = next((v for tag, v in scale.items() if tag in col), (1.0, "", ""))
        for label, g in groups:
            label = label if isinstance(label, tuple) else (label,)
            ok = g[g["status"] == "completed"]
            name = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(others, label)) or "cases"
            ax.plot(ok[x_key].astype(str) if ok[x_key].dtype == object else ok[x_key], ok[col] * factor, marker="o",
                    label=name)
        ax.set_xlabel(x_key.rsplit(".", 1)[-1])
        metric, how = col.split("@")
        ax.set_title(f"{metric[: len(metric) - len(strip)]} ({how})" + (f" [{unit}]" if unit else ""), fontsize=8)
        ax.grid(alpha=0.3)
    if metrics and others:
        axes.ravel()[0].legend(fontsize=7)
    for ax in axes.ravel()[len(metrics):]:
        ax.set_visible(False)
    failed = summary[summary["status"] != "completed"]
    fig.suptitle("planning metrics across the cases" + (f" ({len(failed)} not completed, left out)" if len(failed) else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
