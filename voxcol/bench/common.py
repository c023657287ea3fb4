"""What the benchmarks share: the scene they time (``press_world``), the header line,
and the interleaved timed runs of simulators with their per-stage profile."""

from __future__ import annotations

import json
import os
import statistics
import time

import warp as wp

# The indenter starts where contact begins, with no force yet (the contact radius above
# the tissue for the vertex rule, the thickness for the surface rule) and is driven 2 mm down in the first
# 10 ms (then on at the scene's 20 mm/s), so after the warm-up the collision has contacts.
_PRESS_PATH = ["drivers.press.times=[0.0, 0.01, 0.6]",
               "drivers.press.displacements=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.002], [0.0, 0.0, -0.0125]]"]
IN_CONTACT = {"vertex": ["bodies.indenter.center=[0.0, 0.0, 0.0125]", *_PRESS_PATH],
              "scene": ["bodies.indenter.center=[0.0, 0.0, 0.0102]", *_PRESS_PATH]}
# The benchmarks time the contact rule they were measured with (README), the paper's
# vertex rules as the bundled scenes had them before the surface rule became their
# default (and the sharp-rimmed indenter they had then); rule="scene" takes the scene as it is.
VERTEX_RULE = {
    "cylinder_press": ["collisions.press.eliminator=line", "collisions.press.stiffness=500.0",
                       "collisions.press.check_radius=false", "bodies.indenter.center=[0.0, 0.0, 0.013]",
                       "bodies.indenter.edge_radius=0.0"],
    "implant_inflate": ["collisions.pocket.eliminator=plane3", "collisions.pocket.stiffness=500.0",
                        "bodies.tissue.pocket_clearance=0.0065"],
}
RULES = ("vertex", "scene")
# The explicit substep is what bench step, scaling and peer time. The finer tissue of
# the ~50k case binds the step below the scene's dt, so they take a dt every size accepts.
STEP_WORLD = dict(integrator="explicit", substeps=2000, in_contact=True, device="cpu")
# The surface rule's 10 000 N/m contacts bind the explicit step lower (6.9e-6 s at the
# scene's spacing, less at the ~50k case's): its step world takes 10 000 (3.3e-6 s).
SURFACE_STEP_SUBSTEPS = 10000
WARM_SUBSTEPS = 250
SPACING_20K = 0.0025  # the scene's own tissue spacing [m]: 21853 + 729 vertices


def press_world(overrides=(), *, integrator: str | None = "explicit", substeps: int | None = None,
                threads: int | None = None, in_contact: bool = False, scene: str = "cylinder_press", device=None,
                rule: str = "vertex", **simulation):
    """The World a user gets from ``voxcol.load_scene(scene, overrides=...).build(device)``.

    overrides: ``--set``-style "key=value" strings; integrator: "explicit" or
    "implicit" (None: the scene's); substeps: per frame (None: the scene's);
    threads: ``simulation.threads`` (None: the scene's); in_contact: cylinder_press
    with the indenter starting at its rest distance (``IN_CONTACT``); rule: "vertex"
    (the paper's vertex rule, ``VERTEX_RULE``) or "scene" (the scene's own, the
    surface rule); simulation:
    further ``simulation.*`` keys by name (tolerance=1e-4, max_iterations=500, ...).
    The keyword arguments are applied after ``overrides``, so they win."""
    from ..scene import load_scene

    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    ov = [*(VERTEX_RULE.get(scene, ()) if rule == "vertex" else ()), *(IN_CONTACT[rule] if in_contact else ()), *overrides]
    if integrator is not None:
        ov.append(f"simulation.integrator={integrator}")
    if substeps is not None:
        ov.append(f"simulation.substeps={int(substeps)}")
    if threads is not None:
        ov.append(f"simulation.threads={int(threads)}")
    # JSON spells numbers and booleans the way TOML reads them (1e-05, true).
    ov += [f"simulation.{key}={json.dumps(value)}" for key, value in simulation.items()]
    return load_scene(scene, overrides=ov).build(device)


def header(out, what: str, repeats: int):
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out(f"voxcol bench {what}: warp {wp.config.version}, device cpu, {os.cpu_count()} cores, "
        f"load average {load:.2f} (a busy machine slows the threaded runs), median of {repeats} runs")


def check_repeats(repeats: int, least: int = 3) -> None:
    if repeats < least:
        raise ValueError(f"repeats must be at least {least}, got {repeats!r}")


def timed_runs(sims, substeps: int, repeats: int) -> list[dict]:
    """Interleaved timed runs of each simulator: per sim, the median seconds per
    substep overall ("total") and per stage (the keys of ``Simulator.profile``), and
    the median contact count at the end of a run ("contacts")."""
    samples = [{"total": [], "contacts": []} for _ in sims]
    for _ in range(repeats):
        for sim, acc in zip(sims, samples):
            sim.profile = {}
            t0 = time.perf_counter()
            sim.step(substeps)
            dt = time.perf_counter() - t0
            acc["total"].append(dt / substeps)
            for k, v in sim.profile.items():
                acc.setdefault(k, []).append(v / substeps)
            acc["contacts"].append(sum(c.num_contacts for c in sim.collisions))
            sim.profile = None
    return [{k: statistics.median(v) for k, v in acc.items()} for acc in samples]


def median_call_us(fn, n: int, repeats: int) -> float:
    """Median over ``repeats`` of the mean time [us] of ``n`` calls of ``fn``, after one warm call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return 1e6 * statistics.median(times)
