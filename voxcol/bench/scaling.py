"""``voxcol bench scaling``: cylinder_press with the tissue slab widened from ~10k to
~1M vertices (same spacing, so the same stability limit), ns per vertex per substep,
one thread and all cores, each the median of ``repeats`` (>= 3) timed runs."""

from __future__ import annotations

import math
import time

import warp as wp

from .common import SPACING_20K, STEP_WORLD, check_repeats, header, press_world, timed_runs

SIZES = (10_000, 30_000, 100_000, 300_000)
TISSUE_LAYERS = 13  # z vertex layers of the slab at the 2.5 mm spacing


def tissue_size_for(vertices: int, spacing: float = SPACING_20K) -> float:
    """Slab width [m] that gives about ``vertices`` tissue vertices at ``spacing``."""
    per_side = max(2, round(math.sqrt(vertices / TISSUE_LAYERS)))
    return (per_side - 1) * spacing


def bench_scaling(sizes=None, repeats: int = 3, threads=None, out=print) -> list[dict]:
    """ns per vertex per substep as the tissue slab widens (default ``SIZES``; 1M:
    pass it in ``sizes``)."""
    from ..parallel import resolve_threads

    check_repeats(repeats)
    wp.init()
    nthreads = resolve_threads(threads)
    header(out, "scaling", repeats)
    rows = []
    for n in sizes or SIZES:
        size = tissue_size_for(int(n))
        t0 = time.perf_counter()
        worlds = {t: press_world([f"bodies.tissue.size=[{size:.6f}, {size:.6f}, 0.03]"], threads=t, **STEP_WORLD)
                  for t in sorted({1, nthreads})}
        build = (time.perf_counter() - t0) / len(worlds)
        sims = [w.simulator for w in worlds.values()]
        nv = sum(b.num_vertices for b in sims[0].bodies)
        substeps = max(3, min(100, int(2.0e6 / nv)))
        for sim in sims:
            sim.step(3)
        medians = timed_runs(sims, substeps, repeats)
        rows.append({"contacts": int(medians[0]["contacts"]), "target": int(n), "vertices": nv,
                     "springs": sum(b.num_springs for b in sims[0].bodies), "substeps": substeps, "build_s": build,
                     "ns": [1e9 * m["total"] / nv for m in medians], "threads": list(worlds)})
        for w in worlds.values():
            w.simulator.close()
        del worlds, sims
    ts = rows[0]["threads"]
    out("ns per vertex per substep (full step), tissue widened at 2.5 mm spacing")
    out(f"{'vertices':>9} {'springs':>9} {'contacts':>8} {'substeps':>8} {'build s':>8} "
        + " ".join(f"{'T=' + str(t):>8}" for t in ts) + (f" {'speedup':>8}" if len(ts) > 1 else ""))
    for r in rows:
        line = (f"{r['vertices']:9d} {r['springs']:9d} {r['contacts']:8d} {r['substeps']:8d} {r['build_s']:8.1f} "
                + " ".join(f"{v:8.1f}" for v in r["ns"]))
        if len(ts) > 1:
            line += f" {r['ns'][0] / r['ns'][-1]:8.2f}"
        out(line)
    return rows
