"""Explicit vs implicit on the bundled scenes, and the quasi-static mode.

``run()`` prints the tables (``voxcol bench implicit`` or ``python -m
voxcol.bench.implicit``), over each scene's whole run by default:

* cylinder_press: reaction force against depth, explicit (dt = 22 us, 2 threads) vs
  implicit at each of ``substeps`` per frame. The force is the contact force at
  each frame's end state, the same instant for both; its error is taken over the
  frames where the explicit reaction is above 5 % of its peak, frame by frame.
* implant_inflate (``fill=True``): cavity volume against the fill schedule,
  explicit (dt = 50 us) vs implicit at the scene's dt.
* quasi-static (``quasi_static=True``): every frame of each scene as a load step
  solved to equilibrium (``ImplicitSimulator.solve_equilibrium``): wall time to the
  final equilibrium, steps per load step, the load steps left unsettled.

Real-time factors are simulated seconds per wall second; each ratio compares runs
of the same command on the same machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .common import press_world

EXPLICIT_SUBSTEPS = 1500  # cylinder_press's explicit dt, 22 us (its limit is 24 us)


def press_run(integrator="explicit", substeps=None, frames=18, *, progress=None, **options) -> dict:
    """Run ``frames`` frames of cylinder_press with ``integrator`` at ``substeps`` per
    frame (default: 1500 for explicit, the scene's own for implicit); ``options`` go to
    ``common.press_world`` (overrides, scene, device, or simulation keys such as
    tolerance, max_iterations, coarse). Per frame: time, depth [m], reaction Fz on the
    indenter [N], deepest penetration [m], CG iterations (implicit). Returns a dict."""
    from ..metrics import PenetrationProbe
    from ..runner import advance_frame, frame_snapshot

    if substeps is None and integrator == "explicit":
        substeps = EXPLICIT_SUBSTEPS
    world = press_world(integrator=integrator, substeps=substeps, **options)
    n_sub = world.scene.simulation["substeps"]
    sim = world.simulator
    col = world.collisions["press"]
    drv = world.drivers["press"]
    probe = PenetrationProbe(col.body_a, col.body_b)
    rows = []
    wall = 0.0
    snap = frame_snapshot(world)
    for frame in range(1, frames + 1):
        t0 = time.perf_counter()
        advance_frame(world, lambda: sim.step(n_sub), snap)
        wall += time.perf_counter() - t0
        col.apply()  # the contact force at the frame's end state, the same instant for both integrators
        fa, _ = col.total_contact_force()
        _, _, deepest = probe.measure()
        row = {"frame": frame, "time_s": sim.time, "depth_m": -float(drv.path.displacement(sim.time)[2]),
               "force_z_N": float(fa[2]), "penetration_m": deepest}
        if integrator == "implicit":
            row.update(iterations_max=sim.max_iterations_in_frame, iterations_mean=sim.iterations_in_frame / n_sub,
                       residual_max=sim.max_residual_in_frame, converged=sim.converged_in_frame)
        rows.append(row)
        if progress:
            progress(integrator, n_sub, row)
    return {"integrator": integrator, "substeps": n_sub, "dt_s": sim.dt, "frames": frames, "wall_s": wall,
            "real_time_factor": sim.time / wall, "limit_dt_s": sim.stability_limit().dt_max, "rows": rows}


def force_error(reference: dict, other: dict) -> float:
    """Largest |Fz - Fz_ref| over the frames where |Fz_ref| > 5% of its peak,
    relative to |Fz_ref| of that frame."""
    fr = np.array([r["force_z_N"] for r in reference["rows"]])
    fo = np.array([r["force_z_N"] for r in other["rows"]])[: len(fr)]
    peak = np.abs(fr).max()
    if peak == 0:
        return float("nan")
    sel = np.abs(fr) > 0.05 * peak
    return float(np.max(np.abs(fo[sel] - fr[sel]) / np.abs(fr[sel])))


def table(results: list[dict]) -> str:
    ref = results[0]
    lines = ["| integrator | dt [us] | dt / explicit limit | force err (max, >5% peak) | final Fz [N] | "
             "max penetration [mm] | CG it/step mean (max) | max rel. residual | all converged | wall [s] | RTF | "
             "RTF / explicit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows = r["rows"]
        err = 0.0 if r is ref else force_error(ref, r)
        if r["integrator"] == "implicit":
            mean = np.mean([x["iterations_mean"] for x in rows])
            mx = max(x["iterations_max"] for x in rows)
            it = f"{mean:.1f} ({mx})"
            res = f"{max(x['residual_max'] for x in rows):.2e}"
            conv = str(all(x["converged"] for x in rows))
        else:
            it, res, conv = "-", "-", "-"
        lines.append(
            f"| {r['integrator']} | {r['dt_s'] * 1e6:.1f} | {r['dt_s'] / r['limit_dt_s']:.2f} | {100 * err:.1f}% | "
            f"{rows[-1]['force_z_N']:.4f} | {1e3 * max(x['penetration_m'] for x in rows):.3f} | {it} | {res} | {conv} | "
            f"{r['wall_s']:.1f} | {r['real_time_factor']:.4f} | {r['real_time_factor'] / ref['real_time_factor']:.1f}x |")
    return "\n".join(lines)


def force_table(results: list[dict]) -> str:
    """Reaction force against depth, one column per run."""
    head = "| t [s] | depth [mm] | " + " | ".join(f"{r['integrator']} {r['substeps']}/frame Fz [N]" for r in results)
    lines = [head + " |", "|" + "---|" * (2 + len(results))]
    for i, row in enumerate(results[0]["rows"]):
        cells = [f"{r['rows'][i]['force_z_N']:.4f}" if i < len(r["rows"]) else "" for r in results]
        lines.append(f"| {row['time_s']:.3f} | {row['depth_m'] * 1e3:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fill_run(integrator: str, substeps: int, frames: int | None = None) -> dict:
    """implant_inflate with ``integrator``: per frame the cavity volume [m^3] from the
    end-of-frame positions and its target; wall time of the steps."""
    from ..lattice import cavity_volume
    from ..runner import advance_frame, frame_snapshot

    world = press_world(integrator=integrator, substeps=substeps, scene="implant_inflate")
    sim, fill = world.simulator, world.drivers["fill"]
    rows, wall = [], 0.0
    snap = frame_snapshot(world)
    for frame in range(1, (frames or world.scene.simulation["frames"]) + 1):
        t0 = time.perf_counter()
        advance_frame(world, lambda: sim.step(substeps), snap)
        wall += time.perf_counter() - t0
        rows.append({"frame": frame, "volume_m3": cavity_volume(fill.body), "target_m3": fill.schedule.volume(sim.time)})
    sim.close()
    return {"integrator": integrator, "substeps": substeps, "dt_s": sim.dt, "wall_s": wall,
            "real_time_factor": sim.time / wall, "rows": rows}


def quasi_static_run(scene: str, frames: int | None = None) -> dict:
    """Every frame of ``scene`` as a quasi-static load step, with the scene's
    equilibrium settings; wall time to the final equilibrium."""
    from ..runner import advance_frame, frame_snapshot

    world = press_world(integrator="implicit", scene=scene)
    cfg = world.scene.simulation
    sim = world.simulator
    snap = frame_snapshot(world)
    steps, unsettled, worst = [], 0, 0.0
    info = {}
    t0 = time.perf_counter()
    for frame in range(1, (frames or cfg["frames"]) + 1):
        advance_frame(world, lambda: info.update(sim.solve_equilibrium(
            cfg["equilibrium_tolerance"], cfg["equilibrium_max_steps"], h=cfg["equilibrium_step"],
            time=frame / cfg["frame_rate"], step_tol=cfg["equilibrium_step_tolerance"] or None)), snap)
        steps.append(info["steps"])
        unsettled += not info["converged"]
        worst = max(worst, info["residual_N"])
    wall = time.perf_counter() - t0
    sim.close()
    return {"scene": scene, "load_steps": len(steps), "wall_s": wall, "steps_mean": float(np.mean(steps)),
            "steps_max": max(steps), "unsettled": unsettled, "worst_residual_N": worst,
            "tolerance_N": cfg["equilibrium_tolerance"], "final_residual_N": info["residual_N"]}


def run(frames: int | None = None, substeps=(3, 2), explicit_substeps=None, tolerance: float = 1.0e-3,
        max_iterations: int = 500, cache: str | None = None, timing_frames: int = 6, fill: bool = True,
        quasi_static: bool = True, verbose: bool = True) -> dict:
    """Prints the tables; returns {"press": [...], "fill": [...], "quasi_static": [...]}.

    frames: cylinder_press frames (default its whole run, 40). cache: a JSON file
    keeping the explicit press reference's forces between calls; its real-time
    factor is then measured again over the first ``timing_frames`` frames, so that
    both are timed on the machine as it is now."""
    import warp as wp
    import voxcol

    wp.init()
    frames = frames or voxcol.load_scene("cylinder_press").simulation["frames"]

    def show(kind, n, row):
        if verbose:
            extra = f" it={row.get('iterations_mean', 0):.1f}" if kind == "implicit" else ""
            print(f"  {kind} {n}/frame frame {row['frame']}: depth {row['depth_m'] * 1e3:.2f} mm "
                  f"Fz {row['force_z_N']:.4f} N{extra}", flush=True)

    ref = None
    if cache and Path(cache).exists():
        ref = json.loads(Path(cache).read_text())
        if ref.get("frames") != frames:
            ref = None
        else:
            timed = press_run("explicit", explicit_substeps, timing_frames)
            ref["wall_s"], ref["real_time_factor"] = timed["wall_s"], timed["real_time_factor"]
            ref["timed_frames"] = timing_frames
    if ref is None:
        ref = press_run("explicit", explicit_substeps, frames, progress=show)
        if cache:
            Path(cache).write_text(json.dumps(ref))
    press = [ref]
    for n in substeps:
        press.append(press_run("implicit", n, frames, progress=show, tolerance=tolerance,
                               max_iterations=max_iterations))
    print(f"cylinder_press, {frames} frames:")
    print(table(press))
    print()
    print(force_table(press))
    out = {"press": press, "fill": [], "quasi_static": []}
    if fill:
        explicit = fill_run("explicit", 1000)
        implicit = fill_run("implicit", voxcol.load_scene("implant_inflate").simulation["substeps"])
        out["fill"] = [explicit, implicit]
        print()
        print("implant_inflate, whole run: cavity volume against the fill schedule")
        print("| integrator | dt [us] | largest volume difference to explicit | largest |V - target| / target | "
              "wall [s] | RTF | RTF / explicit |")
        print("|---|---|---|---|---|---|---|")
        for r in out["fill"]:
            diff = max(abs(a["volume_m3"] - b["volume_m3"]) / b["volume_m3"] for a, b in zip(r["rows"], explicit["rows"]))
            track = max(abs(a["volume_m3"] - a["target_m3"]) / a["target_m3"] for a in r["rows"])
            print(f"| {r['integrator']} | {r['dt_s'] * 1e6:.0f} | {100 * diff:.2f}% | {100 * track:.2f}% | "
                  f"{r['wall_s']:.1f} | {r['real_time_factor']:.4f} | "
                  f"{r['real_time_factor'] / explicit['real_time_factor']:.1f}x |")
    if quasi_static:
        out["quasi_static"] = [quasi_static_run(name) for name in ("cylinder_press", "implant_inflate")]
        print()
        print("quasi-static: every frame a load step, solved to equilibrium")
        print("| scene | load steps | wall to the final equilibrium [s] | Newton iterations per load step, mean (max) | "
              "load steps unsettled | worst final residual [N] (tolerance) |")
        print("|---|---|---|---|---|---|")
        for q in out["quasi_static"]:
            print(f"| {q['scene']} | {q['load_steps']} | {q['wall_s']:.1f} | {q['steps_mean']:.1f} ({q['steps_max']}) | "
                  f"{q['unsettled']} | {q['worst_residual_N']:.2e} ({q['tolerance_N']:g}) |")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="cylinder_press frames (default: the whole run)")
    ap.add_argument("--substeps", type=int, nargs="+", default=[3, 2])
    ap.add_argument("--tolerance", type=float, default=1.0e-3)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--cache", default=None, help="JSON file to keep the explicit press reference in")
    ap.add_argument("--no-fill", action="store_true", help="skip implant_inflate's explicit/implicit comparison")
    ap.add_argument("--no-quasi-static", action="store_true", help="skip the quasi-static runs")
    a = ap.parse_args(argv)
    run(a.frames, tuple(a.substeps), tolerance=a.tolerance, max_iterations=a.max_iterations, cache=a.cache,
        fill=not a.no_fill, quasi_static=not a.no_quasi_static)


if __name__ == "__main__":
    main()
