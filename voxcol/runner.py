"""Running a scene: frames, metrics, USD output, progress, interruption and blow-up.

``run_scene`` is what ``voxcol run`` does, usable from Python. Output goes to
temporary files renamed into place when the run ends — completed, interrupted
(Ctrl-C, SIGTERM) or stopped by a numerical blow-up — so a reader never sees a
half-written file and the frames done so far are always kept. An output that cannot
be written (disk full, file too large) raises ``OutputError`` naming the path, with the
temporary files removed and the previous files left as they were. Each output path
is locked for the run (``<path>.lock``): a second run on it fails at once.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import warp as wp

from . import __version__
from .collision import GridOverflowError
from .metrics import ContactForceMeter, PairProbe, inverted_cells, max_displacement, vertex_areas
from . import planning
from .scene import Scene, SceneError, World, load_scene
from .output import MetricsFile, OutputLock
from .usd_writer import USD_EXTENSIONS, OutputError, UsdWriter

EXIT_OK, EXIT_USAGE, EXIT_BLOWUP, EXIT_SIGINT, EXIT_SIGTERM = 0, 2, 3, 130, 143


class Interrupted(Exception):
    """The run was stopped by a signal; ``exit_code`` is 130 (SIGINT) or 143 (SIGTERM)."""

    def __init__(self, signum: int):
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(signal.Signals(signum).name)


class BlowUp(RuntimeError):
    """Positions or velocities became non-finite or left the sane bound."""

    def __init__(self, body: str, frame: int, cause: str):
        self.body, self.frame, self.cause = body, frame, cause
        super().__init__(f"numerical blow-up in body {body!r} at frame {frame}; likely cause: {cause}")


@dataclass
class RunResult:
    """What a run did and where it wrote."""

    scene: Scene
    world: World
    status: str  # "completed", "interrupted", "blow-up"
    frames: int  # frames simulated and written (the initial state is frame 0 in the USD)
    wall_time: float  # [s]
    simulated_time: float  # [s]
    usd_path: Path
    metrics_path: Path
    metrics: list[dict] = field(default_factory=list)
    message: str = ""
    exit_code: int = EXIT_OK
    run_gaps: dict = field(default_factory=dict)  # {pair: PairProbe.run_gaps()}: every frame's gaps pooled

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.simulated_time / self.wall_time if self.wall_time > 0 else math.inf

    def _gap_lines(self, name: str) -> list[str]:
        """The contact gap over the frames in contact: the median and 95th percentile of all
        frames' gaps pooled, the median of the frames' medians and of their 95th
        percentiles, and the worst frame's 95th percentile; then each body's
        contacting vertices alone. First the vertices in contact by their own query, then
        all vertices carrying contact force (with triangle corners that take only a share
        of a reaction)."""
        touching = [r for r in self.metrics if r[f"{name}.contacting_vertices"] > 0]
        if not touching:
            return [f"  contact gap   {name}: no contact in any frame"]
        c = self.world.collisions[name]
        pooled = self.run_gaps.get(name, {})
        lines = [f"  contact gap   {name}: over the {len(touching)} frames in contact (all frames' vertices pooled; "
                 "medians of the frames' figures)"]
        for kind, what in (("own_", "within the contact band by their own query"), ("", "carrying contact force")):
            lines.append(f"                vertices {what}:")
            for side, who in (("", "both bodies"), ("b_", f"{c.body_b.name}'s vertices"),
                              ("a_", f"{c.body_a.name}'s vertices")):
                key = f"{name}.{side}{kind}gap"
                frames = [r for r in touching if not math.isnan(r.get(f"{key}_median_m", math.nan))]
                if frames:
                    med = float(np.median([r[f"{key}_median_m"] for r in frames]))
                    p95 = [r[f"{key}_p95_m"] for r in frames]
                    all_med, all_p95 = pooled.get(f"{side}{kind}", (math.nan, math.nan))
                    lines.append(f"                  {who}: median {all_med * 1e3:.3f} mm, p95 {all_p95 * 1e3:.3f} mm; "
                                 f"frames' median {med * 1e3:.3f} mm, p95 {float(np.median(p95)) * 1e3:.3f} mm (worst "
                                 f"frame p95 {max(p95) * 1e3:.3f} mm)")
        return lines

    def summary(self) -> str:
        """The end-of-run report the CLI prints: frames, wall time, real-time factor,
        contacts, penetration both ways, contact gap, fill, CG convergence, output paths."""
        result = self
        rows = result.metrics
        lines = [f"voxcol: {result.scene.name}: {result.status}" + (f" — {result.message}" if result.message else "")]
        if result.scene.simulation["quasi_static"]:
            lines.append(f"  frames        {result.frames} load steps, quasi-static ({result.simulated_time:.3f} s of "
                         "schedule)")
        else:
            lines.append(f"  frames        {result.frames} ({result.simulated_time:.3f} s simulated, "
                         f"dt = {result.world.simulator.dt:.3g} s)")
        lines.append(f"  wall time     {result.wall_time:.1f} s (real-time factor {result.real_time_factor:.3g})")
        for body in result.world.bodies.values():
            report = getattr(body, "mesh_report", None)
            if report is not None:
                lines.append(f"  mesh          {body.name}: {report.line()}")
                lines.extend(f"                {note}" for note in report.notes)
        if rows:
            last = rows[-1]
            lines.append(f"  contacts      {last['contacts']} at the last frame, max {max(r['contacts'] for r in rows)}")
            for name, c in result.world.collisions.items():
                for side, body in (("", c.body_b), ("a_", c.body_a)):  # B inside A, then A inside B
                    worst = max(r[f"{name}.{side}max_penetration_m"] for r in rows)
                    frac = max(r[f"{name}.{side}inside_fraction"] for r in rows)
                    lines.append(f"  penetration   {name}: deepest {worst * 1e3:.3f} mm, at most {frac:.2%} of "
                                 f"{body.name}'s surface inside (winding number)")
                lines.extend(self._gap_lines(name))
            for name, c in result.world.collisions.items():
                if c.grid_growths:
                    lines.append(f"  voxel grid    {name}: body A left it, regrown {c.grid_growths} times (its frame "
                                 f"recomputed each time) to {' x '.join(map(str, c.data.dims))} voxels")
            for name, d in result.world.drivers.items():
                if f"{name}.volume_ml" in last:
                    lines.append(f"  volume        {name}: {last[name + '.volume_ml']:.1f} ml "
                                 f"(target {last[name + '.target_ml']:.1f} ml)")
        if rows and "cg_converged" in rows[0]:
            sim = result.world.simulator
            mean = sum(r["cg_iterations_mean"] for r in rows) / len(rows)
            lines.append(f"  implicit CG   {mean:.1f} iterations per step on average, at most "
                         f"{max(r['cg_iterations_max'] for r in rows)}, worst relative residual "
                         f"{max(r['cg_residual_max'] for r in rows):.3g} (tolerance {sim.tolerance:g})")
            failed = [r["frame"] for r in rows if not r["cg_converged"]]
            if failed:
                lines.append(f"  WARNING       CG did not converge in {len(failed)} of {len(rows)} frames "
                             f"(frames {_frame_list(failed)}; "
                             f"cap {sim.max_iterations} iterations): raise simulation.max_iterations or substeps")
            else:
                lines.append("                converged in every frame")
        if rows and "equilibrium_converged" in rows[0]:
            tol = result.scene.simulation["equilibrium_tolerance"]
            step_tol = result.scene.simulation["equilibrium_step_tolerance"]
            steps = [r["equilibrium_steps"] for r in rows]
            measured = [r["equilibrium_step_m"] for r in rows if np.isfinite(r["equilibrium_step_m"])]
            step = f"{max(measured):.3g} m" if measured else "none solved"
            step_test = f"tolerance {step_tol:g} m" if step_tol else "no step test: equilibrium_step_tolerance = 0"
            lines.append(f"  equilibrium   {sum(steps) / len(steps):.1f} Newton iterations per load step on average, "
                         f"at most {max(steps)}; largest final residual force "
                         f"{max(r['equilibrium_residual_N'] for r in rows):.3g} N (tolerance {tol:g} N), largest "
                         f"final Newton step {step} ({step_test}); "
                         f"median wall time per load step {float(np.median([r['wall_time_s'] for r in rows])):.3g} s"
                         + _moving_median(rows))
            unsettled = [r["frame"] for r in rows if not r["equilibrium_converged"] and not r.get("equilibrium_stalled")]
            stalled = [r["frame"] for r in rows if r.get("equilibrium_stalled") and not r["equilibrium_converged"]]
            if stalled:
                lines.append(f"  WARNING       the line search found no lower energy in {len(stalled)} of {len(rows)} "
                             f"load steps (frames {_frame_list(stalled)}), left unsettled at the last accepted state")
            if unsettled:
                lines.append(f"  WARNING       no equilibrium within {result.scene.simulation['equilibrium_max_steps']} "
                             f"steps in {len(unsettled)} of {len(rows)} load steps (frames {_frame_list(unsettled)}): raise "
                             "simulation.equilibrium_max_steps, equilibrium_tolerance or equilibrium_step_tolerance")
        for name in result.world.bodies:
            tangled = [r["frame"] for r in rows if r.get(f"{name}.inverted_cells", 0) > 0]
            if tangled:
                lines.append(f"  WARNING       {name}: cells inverted in {len(tangled)} of {len(rows)} frames (frames "
                             f"{_frame_list(tangled)}; {rows[-1][name + '.inverted_cells']} at the last, at most "
                             f"{max(r[name + '.inverted_cells'] for r in rows)}): its lattice tangled there, and figures near "
                             "those cells mean nothing (the CSV's inverted_cells; a finer spacing, or a gentler load)")
        lines.extend(planning.summary_lines(rows))
        lines.append(f"  wrote         {result.usd_path}")
        lines.append(f"                {result.metrics_path}")
        return "\n".join(lines)


def _moving_median(rows: list[dict]) -> str:
    """The median wall time [s] of the load steps that took a Newton iteration, where some
    took none (already settled at their start: implant_inflate's frames before the
    expander touches and after the fill ends), which the median of all of them counts
    at about 0.01 s each."""
    moving = [r["wall_time_s"] for r in rows if r["equilibrium_steps"] > 0]
    if not moving or len(moving) == len(rows):
        return ""
    return f" ({float(np.median(moving)):.3g} s over the {len(moving)} that took a Newton iteration)"


def frame_snapshot(world: World) -> dict:
    """Arrays to hold each body's positions and velocities at a frame's start."""
    return {name: (wp.empty_like(b.positions), wp.empty_like(b.velocities)) for name, b in world.bodies.items()}


def advance_frame(world: World, advance, snap: dict, on_redo=None) -> int:
    """Runs ``advance()`` (one frame of ``world``); when a collision's pair capacity
    overflowed in it or a vertex of its body A left the voxel grid (the capacity or
    the grid has grown), puts the bodies, clock and drivers back to the frame's
    start, calls ``on_redo`` and runs it again: no frame is kept with contacts
    dropped. Returns the redo count."""
    sim = world.simulator
    for name, b in world.bodies.items():
        wp.copy(snap[name][0], b.positions)
        wp.copy(snap[name][1], b.velocities)
    clock = (sim.time, sim.substeps_done)
    redos = 0
    while True:
        advance()
        if not any([c.check_overflow() for c in world.collisions.values()]):
            return redos
        redos += 1
        for name, b in world.bodies.items():
            wp.copy(b.positions, snap[name][0])
            wp.copy(b.velocities, snap[name][1])
        sim.time, sim.substeps_done = clock
        for d in world.drivers.values():
            d.set_time(sim.time)
        for c in world.collisions.values():
            c.restored()
        if on_redo is not None:
            on_redo()


@contextlib.contextmanager
def _signals_deferred(on_term):
    """SIGINT and SIGTERM wait until the block is done, then act as the handlers in
    force before it would have (a signal between a frame's metrics row and its USD
    frame left the CSV one frame ahead of the USD): a callable handler is called, an
    ignored signal stays ignored, SIGINT's default raises KeyboardInterrupt and
    SIGTERM's default ``on_term``."""
    pending = []
    keep = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s, handler in keep.items():
        if handler is not signal.SIG_IGN:
            signal.signal(s, lambda signum, _frame: pending.append(signum))
    try:
        yield
    finally:
        for s, handler in keep.items():
            signal.signal(s, handler)
    if pending:
        signum = pending[0]
        handler = keep[signum]
        if callable(handler):
            handler(signum, None)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        else:
            on_term(signum, None)


def _frame_list(frames: list[int], most: int = 10) -> str:
    return ", ".join(map(str, frames[:most])) + (", ..." if len(frames) > most else "")


def check_writable(path: Path, what: str) -> None:
    """SceneError unless a file can be created at ``path`` (nothing is created)."""
    parent = path.parent if str(path.parent) else Path(".")
    if path.exists() and path.is_dir():
        raise SceneError(str(path), what, "is a directory")
    if not parent.is_dir():
        raise SceneError(str(path), what, f"directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SceneError(str(path), what, f"directory {str(parent)!r} is not writable")


class _Frames:
    """Per-frame measurements of a world, as flat dicts (one CSV row each)."""

    def __init__(self, world: World):
        self.world = world
        self.probes = {name: PairProbe(c.body_a, c.body_b) for name, c in world.collisions.items()}
        self.meters = {name: ContactForceMeter(c) for name, c in world.collisions.items()}
        world.simulator.observers.extend(self.meters.values())
        self.areas = {name: vertex_areas(b.rest_positions.numpy().astype(np.float64), b.surface_triangles_np,
                                         b.num_vertices) for name, b in world.bodies.items()}
        self.planning = planning.PlanningMeter(world)

    def contact_pressure(self) -> dict[str, np.ndarray]:
        """Per-vertex contact pressure [Pa]: |contact force| over the vertex's area."""
        force = {name: np.zeros(b.num_vertices) for name, b in self.world.bodies.items()}
        for c in self.world.collisions.values():
            force[c.body_a.name] += np.linalg.norm(c.contact_force_a.numpy(), axis=1)
            force[c.body_b.name] += np.linalg.norm(c.contact_force_b.numpy(), axis=1)
        return {name: np.divide(f, self.areas[name], out=np.zeros_like(f), where=self.areas[name] > 0)
                for name, f in force.items()}

    def row(self, frame: int, sim_time: float, wall: float) -> dict:
        w = self.world
        row = {"frame": frame, "time_s": sim_time, "wall_time_s": wall,
               "contacts": sum(c.num_contacts for c in w.collisions.values())}
        for name, c in w.collisions.items():
            fa = self.meters[name].mean()  # averaged over the frame's substeps
            row[f"{name}.contacts"] = c.num_contacts
            row[f"{name}.a_outside_grid"] = c.a_outside_grid  # before the frame's regrowth, if any
            # Contacting = nonzero force in the frame's last substep: the vertices the
            # USD shows with contact pressure.
            probe = self.probes[name].measure(c.contact_force_a, c.contact_force_b, *c.own_contacts())
            row.update({f"{name}.{key}": value for key, value in probe.items()})
            row[f"{name}.force_on_a_x_N"], row[f"{name}.force_on_a_y_N"], row[f"{name}.force_on_a_z_N"] = map(float, fa)
        for name, d in w.drivers.items():
            row.update({f"{name}.{key}": value for key, value in d.metrics(sim_time).items()})
        for name, wall_term in w.walls.items():
            row[f"{name}.force_z_N"] = float(wall_term.mean_force()[2])  # averaged over the frame's substeps
        for name, b in w.bodies.items():
            x = b.positions.numpy()  # one read for both
            row[f"{name}.max_displacement_m"] = max_displacement(b, x)
            inverted = inverted_cells(b, x)
            if inverted is not None:
                row[f"{name}.inverted_cells"] = inverted
        row.update(w.simulator.frame_metrics())  # the implicit integrator's CG figures
        row.update(self.planning.row())
        return row


def _likely_cause(world: World) -> str:
    sim = world.simulator
    limit = sim.stability_limit()
    for name, c in world.collisions.items():
        k_springs = max(float(c.body_a.springs.stiffness.numpy().max()), float(c.body_b.springs.stiffness.numpy().max()))
        if c.eliminator.stiffness > 20.0 * k_springs:
            return (f"contact stiffness of collisions.{name} ({c.eliminator.stiffness:.3g} N/m) is far above the "
                    f"bodies' springs ({k_springs:.3g} N/m); lower it or add substeps")
    return (f"time step dt={sim.dt:.3g} s against the explicit stability limit {limit.dt_max:.3g} s "
            f"(strains beyond a material's strain_limit raise the tangent stiffness); add substeps")


def _check_sane(world: World, frame: int, bound: float) -> None:
    for name, b in world.bodies.items():
        x = b.positions.numpy()
        v = b.velocities.numpy()
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
            raise BlowUp(name, frame, _likely_cause(world))
        if np.abs(x - b.rest_positions.numpy()).max() > bound:
            raise BlowUp(name, frame, _likely_cause(world))


def run_scene(
    scene: Scene | str | Path,
    *,
    usd: str | Path | None = None,
    metrics: str | Path | None = None,
    frames: int | None = None,
    device: str | None = None,
    overrides=(),
    on_frame: Callable[[dict], None] | None = None,
    progress: bool = False,
) -> RunResult:
    """Run a scene to the end (or until interrupted or blown up) and write its output.

    scene: a Scene, a scene file or a bundled scene name; usd, metrics: output paths
    (default: the scene's [output], else <name>.usdc / .csv); frames: override the
    frame count; device: override the Warp device; overrides: ``KEY=VALUE`` strings;
    on_frame: called with each frame's metrics row; progress: show a tqdm bar.
    Raises SceneError for bad input before anything is written.
    """
    if not isinstance(scene, Scene):
        scene = load_scene(scene, overrides)
    usd_path, metrics_path = scene.output_paths(usd and str(usd), metrics and str(metrics))
    if usd_path.suffix not in USD_EXTENSIONS:
        raise SceneError(str(usd_path), "output.usd", "must end in .usd, .usda or .usdc")
    check_writable(usd_path, "output.usd")
    check_writable(metrics_path, "output.metrics")
    n_frames = scene.simulation["frames"] if frames is None else frames
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
        raise SceneError(scene.source, "--frames", f"must be a positive integer, got {n_frames!r}")
    with OutputLock({usd_path: "USD output", metrics_path: "metrics"}):
        return _run(scene, usd_path, metrics_path, n_frames, device, on_frame, progress)


def _run(scene: Scene, usd_path: Path, metrics_path: Path, n_frames: int, device, on_frame, progress) -> RunResult:
    world = scene.build(device)
    sim = world.simulator
    cfg = scene.simulation
    substeps = cfg["substeps"]
    quasi_static = cfg["quasi_static"]
    extent = max(float(np.linalg.norm(np.subtract(*b.bounds()))) for b in world.bodies.values())
    bound = 10.0 * extent + 1.0
    measure = _Frames(world)
    meta = {
        "voxcol_version": __version__, "warp_version": wp.config.version, "device": str(sim.bodies[0].device),
        "threads": sim.threads, "integrator": cfg["integrator"], "quasi_static": quasi_static,
        "scene": scene.name, "scene_source": scene.source, "scene_sha256": scene.content_hash,
        "overrides": " ".join(scene.overrides), "dt_s": sim.dt, "substeps": substeps,
        "host": platform.node(),
    }
    out = scene.config["output"]
    writer = UsdWriter(usd_path, list(world.bodies.values()), frame_rate=scene.simulation["frame_rate"],
                       metadata=meta, max_pressure=out["pressure_color_max"],
                       max_displacement=out["displacement_color_max"])
    try:
        metrics_out = MetricsFile(metrics_path)
    except OutputError:
        writer.abort()
        raise
    try:
        writer.write_frame(0, None, measure.contact_pressure())
    except OutputError:
        metrics_out.abort()
        raise

    snap = frame_snapshot(world)
    rows: list[dict] = []
    status, message, code = "completed", "", EXIT_OK
    start = time.perf_counter()
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM,)}

    def on_term(signum, _frame):
        raise Interrupted(signum)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_frames, unit="frame", desc=scene.name, dynamic_ncols=True)
    try:
        signal.signal(signal.SIGTERM, on_term)
        for frame in range(1, n_frames + 1):
            t0 = time.perf_counter()
            equilibrium = {}

            def advance():
                if quasi_static:  # a load step: drivers and fill at the frame's time, then equilibrium
                    equilibrium.update(sim.solve_equilibrium(
                        cfg["equilibrium_tolerance"], cfg["equilibrium_max_steps"], h=cfg["equilibrium_step"],
                        time=frame / cfg["frame_rate"], step_tol=cfg["equilibrium_step_tolerance"] or None))
                else:
                    sim.step(substeps)

            def drop_measures():
                for meter in measure.meters.values():
                    meter.mean()  # drop the discarded frame's forces
                for wall_term in world.walls.values():
                    wall_term.mean_force()

            advance_frame(world, advance, snap, on_redo=drop_measures)
            _check_sane(world, frame, bound)
            wall = time.perf_counter() - t0
            row = measure.row(frame, sim.time, wall)
            if quasi_static:
                row.update({"equilibrium_steps": equilibrium["steps"],
                            "equilibrium_residual_N": equilibrium["residual_N"],
                            "equilibrium_step_m": equilibrium["step_m"],
                            "equilibrium_converged": bool(equilibrium["converged"]),
                            "equilibrium_stalled": bool(equilibrium["stalled"])})
            # One shared copy of the column names, not one per row: a long run keeps
            # every row (RunResult.metrics), at about half the memory this way.
            row = {sys.intern(k): v for k, v in row.items()}
            pressure = measure.contact_pressure()
            with _signals_deferred(on_term):  # the row and the USD frame are kept together or not at all
                rows.append(row)
                metrics_out.write(row)
                writer.write_frame(frame, None, pressure)
            if on_frame:
                on_frame(row)
            if bar is not None:
                bar.set_postfix_str(f"t={sim.time:.3f} s, contacts={row['contacts']}", refresh=False)
                bar.update(1)
    except KeyboardInterrupt:
        status, code, message = "interrupted", EXIT_SIGINT, "interrupted by SIGINT (Ctrl-C)"
    except Interrupted as e:
        status, code, message = "interrupted", e.exit_code, f"interrupted by {e}"
    except BlowUp as e:
        status, code, message = "blow-up", EXIT_BLOWUP, str(e)
    except GridOverflowError as e:  # A outgrew any grid the budget allows: a body running away
        status, code, message = "blow-up", EXIT_BLOWUP, f"at frame {frame}: {e}"
    except OutputError:
        status = "failed"
        raise
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if bar is not None:
            bar.close()
        wall_time = time.perf_counter() - start
        if status == "failed":  # nothing of this run is kept; the previous files stay
            writer.abort()
            metrics_out.abort()
        else:
            writer.update_metadata({"status": status, "frames_written": len(rows)})
            try:
                # Both files complete on disk before either is renamed into place, so
                # a full disk leaves the previous pair, not a new USD with an old CSV.
                metrics_out.finish()
                writer.close()
                metrics_out.commit()
            except OutputError:
                writer.abort()
                metrics_out.abort()
                raise
    return RunResult(scene, world, status, len(rows), wall_time, len(rows) / scene.simulation["frame_rate"],
                     usd_path, metrics_path, rows, message, code,
                     {name: probe.run_gaps() for name, probe in measure.probes.items()})
