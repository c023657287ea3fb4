"""``voxcol bench step``: the full cylinder_press substep (springs + collision +
integration + drivers) timed per stage at ~20k and ~50k vertices, one thread and all
cores, plus the launch overhead of ``wp.launch`` against recorded launches and the
pool's fork-join cost.

Every number is the median of ``repeats`` (>= 3) timed runs after a warm-up; the
indenter starts at the contact radius and is pushed 2 mm in within the warm-up, so
the collision stage handles contacts throughout (``common.IN_CONTACT``).
"""

from __future__ import annotations

import os

import warp as wp

from .common import (SPACING_20K, STEP_WORLD, SURFACE_STEP_SUBSTEPS, WARM_SUBSTEPS, check_repeats, header, median_call_us, press_world,
                     timed_runs)

SPACING_50K = 0.0019  # 46656 + 729 vertices (finer still breaks the scene's dt)


def step_substeps(rule: str) -> dict:
    """The step world's substeps for ``rule`` (the surface rule's contacts bind dt lower)."""
    return {"substeps": SURFACE_STEP_SUBSTEPS} if rule == "scene" else {}


def recorded_launches(sim) -> int:
    """Kernel launches a one-thread substep of ``sim`` replays from records
    (``record_cmd``) rather than through ``wp.launch``: the model's spring forces and
    its integration (``Simulator.plan``). The copies, collisions, force terms and
    drivers launch the same way with or without records."""
    plan = sim.plan
    return sum(len(launches) for launches in plan.springs) + sum(len(launches) for launches in plan.integrate)


def launch_overhead(repeats: int = 5) -> dict:
    """Per-launch cost [us] of the integrate kernel on one vertex: wp.launch against a
    recorded launch; and the WorkerPool's empty fork-join at all cores."""
    from ..kernels import integrate as ik
    from ..parallel import WorkerPool

    a = [wp.zeros(1, dtype=wp.vec3) for _ in range(3)]
    w = wp.zeros(1, dtype=float)
    args = [a[0], a[1], a[2], w, wp.vec3(0.0, 0.0, 0.0), 1.0, 1e-5]
    rec = wp.launch(ik.integrate_semi_implicit_euler, dim=1, inputs=args, record_cmd=True)
    res = {
        "wp.launch": median_call_us(lambda: wp.launch(ik.integrate_semi_implicit_euler, dim=1, inputs=args), 2000,
                                    repeats),
        "recorded": median_call_us(rec.launch, 2000, repeats),
    }
    pool = WorkerPool(os.cpu_count() or 1)
    jobs = [None] * pool.size
    res["pool fork-join"] = median_call_us(lambda: pool.run(jobs), 2000, repeats)
    pool.close()
    return res


def bench_step(spacings=(SPACING_20K, SPACING_50K), repeats: int = 5, threads=None, out=print,
               rules=("vertex", "scene")) -> list[dict]:
    """The full substep per stage at each tissue spacing, one thread and ``threads``,
    for each contact rule (``common.press_world``: "vertex", the paper's line rule;
    "scene", the scene's surface rule), all timed interleaved in one run."""
    from ..parallel import resolve_threads

    check_repeats(repeats)
    wp.init()
    nthreads = resolve_threads(threads)
    header(out, "step", repeats)
    rows = []
    for spacing in spacings:
        worlds = {(rule, t): press_world([f"bodies.tissue.spacing={spacing}"], threads=t, rule=rule,
                                         **{**STEP_WORLD, **step_substeps(rule)})
                  for rule in rules for t in sorted({1, nthreads})}
        sims = [w.simulator for w in worlds.values()]
        nv = sum(b.num_vertices for b in sims[0].bodies)
        ns = sum(b.num_springs for b in sims[0].bodies)
        substeps = max(20, int(2.0e6 / nv))
        for sim in sims:
            sim.step(WARM_SUBSTEPS)  # warm: loads modules, records launches, starts the pool, touches
        medians = timed_runs(sims, substeps, repeats)
        base = {rule: m["total"] for (rule, t), m in zip(worlds, medians) if t == 1}
        for (rule, t), m in zip(worlds, medians):
            rows.append({"spacing": spacing, "vertices": nv, "springs": ns, "threads": t, "rule": rule,
                         "eliminator": worlds[rule, t].collisions["press"].eliminator.name,
                         "contacts": int(m["contacts"]),
                         "ms": 1e3 * m["total"], "ns_per_vertex": 1e9 * m["total"] / nv,
                         "springs_ms": 1e3 * m.get("springs", 0.0), "collision_ms": 1e3 * m.get("collision", 0.0),
                         "integrate_ms": 1e3 * m.get("integrate", 0.0), "drivers_ms": 1e3 * m.get("drivers", 0.0),
                         "speedup": base[rule] / m["total"], "launches": recorded_launches(sims[0])})
        for w in worlds.values():
            w.simulator.close()
    lo = launch_overhead(repeats)
    # Without records each of those launches would pay wp.launch's argument packing
    # instead of the record's replay; nothing else in the substep differs.
    extra_ms = 1e-3 * (lo["wp.launch"] - lo["recorded"])
    one_thread = {(r["spacing"], r["rule"]): r["ms"] for r in rows if r["threads"] == 1}
    for r in rows:
        r["legacy_ms"] = one_thread[r["spacing"], r["rule"]] + r["launches"] * extra_ms
    out("ms per substep (springs: with T > 1 the whole force phase, the collision overlapped on thread 0)")
    out(f"{'spacing':>8} {'vertices':>9} {'springs':>8} {'rule':>8} {'contacts':>8} {'T':>3} {'ms/sub':>8} {'ns/vert':>8} "
        f"{'springs':>8} {'collide':>8} {'integr':>8} {'drivers':>8} {'speedup':>8} {'wp.launch':>9}")
    for r in rows:
        legacy = f"{r['legacy_ms']:9.3f}" if r["threads"] == 1 else f"{'':>9}"
        out(f"{r['spacing']:8.4f} {r['vertices']:9d} {r['springs']:8d} {r['eliminator']:>8} {r['contacts']:8d} {r['threads']:3d} "
            f"{r['ms']:8.3f} {r['ns_per_vertex']:8.1f} {r['springs_ms']:8.3f} {r['collision_ms']:8.3f} "
            f"{r['integrate_ms']:8.3f} {r['drivers_ms']:8.3f} {r['speedup']:8.2f} {legacy}")
    out(f"wp.launch: the same one-thread substep with its {rows[0]['launches'] if rows else 0} recorded launches "
        f"paying wp.launch's cost instead (ms/sub + launches x (wp.launch - recorded), from the overhead below)")
    for spacing in spacings:
        one = {r["rule"]: r for r in rows if r["spacing"] == spacing and r["threads"] == 1}
        if "vertex" in one and "scene" in one and one["vertex"]["collision_ms"] > 0:
            out(f"collision stage at spacing {spacing:g}, one thread: {one['scene']['eliminator']} "
                f"{one['scene']['collision_ms']:.3f} ms / {one['vertex']['eliminator']} "
                f"{one['vertex']['collision_ms']:.3f} ms = {one['scene']['collision_ms'] / one['vertex']['collision_ms']:.2f}x")
    out("launch overhead [us]: " + ", ".join(f"{k} {v:.2f}" for k, v in lo.items())
        + " (the threaded substep does 2 fork-joins)")
    return rows
