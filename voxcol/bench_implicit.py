"""Explicit vs implicit on cylinder_press: reaction force against depth, penetration,
CG iterations and real-time factor.

``run()`` prints the comparison table (``voxcol bench implicit`` or
``python -m voxcol.bench_implicit``). The explicit path runs the scene's own dt;
each implicit run takes ``substeps`` steps per frame (dt = 1/(frame_rate*substeps)).
Both start from the same scene and run the same frames; the force error is taken
over the frames where the explicit reaction is above 5% of its peak, relative to
that peak and frame by frame.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


EXPLICIT_SUBSTEPS = 1500  # cylinder_press's explicit dt, 22 us (its limit is 24 us)


def press_world(integrator: str = "explicit", substeps: int | None = None, *, scene="cylinder_press", device=None,
                overrides=(), **implicit_options):
    """The scene's World with ``integrator`` at ``substeps`` per frame (default: 1500
    for explicit, the scene's own for implicit); ``implicit_options`` replace the
    scene's ImplicitSimulator arguments (tolerance, max_iterations, coarse, ...)."""
    import voxcol
    from voxcol.implicit import ImplicitSimulator

    if substeps is None and integrator == "explicit":
        substeps = EXPLICIT_SUBSTEPS
    ov = [*overrides, f"simulation.integrator={integrator}"] + ([f"simulation.substeps={substeps}"] if substeps else [])
    sc = voxcol.load_scene(scene, overrides=ov)
    world = sc.build(device)
    if integrator == "implicit" and implicit_options:
        s0, cfg = world.simulator, sc.simulation
        s0.close()
        options = dict(tolerance=cfg["tolerance"], max_iterations=cfg["max_iterations"], threads=cfg["threads"],
                       coarse=cfg["coarse"], coarse_refresh=cfg["coarse_refresh"])
        options.update(implicit_options)
        world.simulator = ImplicitSimulator(s0.bodies, s0.collisions, s0.drivers, list(world.walls.values()),
                                            dt=s0.dt, gravity=s0.gravity, damping=s0.damping, **options)
    return world, sc.simulation["substeps"]


def press_run(integrator="explicit", substeps=None, frames=18, *, progress=None, **options) -> dict:
    """Run ``frames`` frames; per frame: time, depth [m], reaction Fz on the indenter
    [N], deepest penetration [m], CG iterations (implicit). Returns a dict."""
    from voxcol.metrics import PenetrationProbe

    world, n_sub = press_world(integrator, substeps, **options)
    sim = world.simulator
    col = world.collisions["press"]
    drv = world.drivers["press"]
    probe = PenetrationProbe(col.body_a, col.body_b)
    rows = []
    wall = 0.0
    for frame in range(1, frames + 1):
        t0 = time.perf_counter()
        sim.step(n_sub)
        col.check_overflow()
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


def run(frames: int = 18, substeps=(15, 5, 2, 1), explicit_substeps=None, tolerance: float = 1.0e-3,
        max_iterations: int = 500, cache: str | None = None, timing_frames: int = 6,
        verbose: bool = True) -> list[dict]:
    """Explicit (the scene's dt) vs implicit at each of ``substeps`` per frame, over the
    first ``frames`` frames (18 = approach and the full 10 mm press); prints the tables.
    cache: a JSON file keeping the explicit reference's forces between calls; its
    real-time factor is then measured again over the first ``timing_frames`` frames
    (contact starts in frame 4), so that both are timed on the machine as it is now."""
    import warp as wp

    wp.config.quiet = True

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
    results = [ref]
    for n in substeps:
        results.append(press_run("implicit", n, frames, progress=show, tolerance=tolerance,
                                 max_iterations=max_iterations))
    print(table(results))
    print()
    print(force_table(results))
    return results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=18)
    ap.add_argument("--substeps", type=int, nargs="+", default=[15, 5, 2, 1])
    ap.add_argument("--tolerance", type=float, default=1.0e-3)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--cache", default=None, help="JSON file to keep the explicit reference in")
    a = ap.parse_args(argv)
    run(a.frames, tuple(a.substeps), tolerance=a.tolerance, max_iterations=a.max_iterations, cache=a.cache)


if __name__ == "__main__":
    main()
