"""Step benchmarks: ``voxcol bench step``, ``voxcol bench scaling``, ``voxcol bench peer``.

step:    the full cylinder_press substep (springs + collision + integration + drivers)
         timed per stage at ~20k and ~50k vertices, one thread and all cores, plus the
         launch overhead of ``wp.launch`` against recorded launches and the pool's
         fork-join cost.
scaling: cylinder_press with the tissue slab widened from ~10k to ~1M vertices (same
         spacing, so the same stability limit), ns per vertex per substep.
peer:    the same lattices and contact in Newton (``pip install newton``,
         SolverSemiImplicit with particle contact), timed in the same run, and the
         two contact stages alone on identical point sets.

Every number is the median of ``repeats`` (>= 3) timed runs after a warm-up; the
indenter starts at the contact radius and is pushed 2 mm in within the warm-up, so
the collision stage handles contacts throughout (``IN_CONTACT``).
"""

from __future__ import annotations

import math
import os
import statistics
import time

import numpy as np
import warp as wp

SPACING_20K = 0.0025  # the scene's own: 21853 + 729 vertices
SPACING_50K = 0.0019  # 46656 + 729 vertices (finer still breaks the scene's dt)
# The indenter starts at the contact radius and is driven 2 mm down in the first 10 ms
# (then on at the scene's 20 mm/s), so after the warm-up the collision has contacts.
IN_CONTACT = ["bodies.indenter.center=[0.0, 0.0, 0.0125]", "drivers.press.times=[0.0, 0.01, 0.6]",
              "drivers.press.displacements=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.002], [0.0, 0.0, -0.0125]]"]
WARM_SUBSTEPS = 250
TISSUE_LAYERS = 13  # z vertex layers of the slab at the 2.5 mm spacing


def _load():
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def _header(out, what: str, repeats: int):
    out(f"voxcol bench {what}: warp {wp.config.version}, device cpu, {os.cpu_count()} cores, "
        f"load average {_load():.2f} (a busy machine slows the threaded runs), median of {repeats} runs")


def press_world(overrides=(), threads=None, device="cpu"):
    """The cylinder_press world with ``overrides``, in contact from the start."""
    from .scene import load_scene

    # The explicit substep is what these benchmarks time. The finer tissue of the ~50k
    # case binds the step below the scene's dt, so take a dt every size accepts.
    ov = [*IN_CONTACT, "simulation.integrator=explicit", "simulation.substeps=2000", *overrides]
    if threads is not None:
        ov.append(f"simulation.threads={int(threads)}")
    return load_scene("cylinder_press", overrides=ov).build(device)


def tissue_size_for(vertices: int, spacing: float = SPACING_20K) -> float:
    """Slab width [m] that gives about ``vertices`` tissue vertices at ``spacing``."""
    per_side = max(2, round(math.sqrt(vertices / TISSUE_LAYERS)))
    return (per_side - 1) * spacing


def _timed_runs(sims, substeps: int, repeats: int) -> list[dict]:
    """Interleaved timed runs of each simulator: per sim, the median seconds per
    substep overall and per stage."""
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


def _legacy_substep(sim):
    """The substep as it was before recorded launches: wp.launch every kernel."""
    from .kernels import integrate as ik
    from .kernels import springs as sk

    for body in sim.bodies:
        wp.copy(body.forces, body.external_forces)
        if body.num_springs:
            wp.launch(sk.accumulate_spring_forces, dim=body.num_springs,
                      inputs=[body.springs, body.positions, body.velocities], outputs=[body.forces],
                      device=body.device)
    for col in sim.collisions:
        col.apply()
    for term in sim.force_terms:
        term.apply_forces()
    g = wp.vec3(*sim.gravity)
    for body in sim.bodies:
        wp.launch(ik.integrate_semi_implicit_euler, dim=body.num_vertices,
                  inputs=[body.positions, body.velocities, body.forces, body.inv_masses, g, sim._decay, sim.dt],
                  device=body.device)
    t0 = sim.time
    sim.substeps_done += 1
    sim.time = sim.substeps_done * sim.dt
    for drv in sim.drivers:
        drv.apply(t0, sim.time)


def _median_call_us(fn, n: int, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return 1e6 * statistics.median(times)


def launch_overhead(repeats: int = 5) -> dict:
    """Per-launch cost [us] of the integrate kernel on one vertex: wp.launch against a
    recorded launch; and the WorkerPool's empty fork-join at all cores."""
    from .kernels import integrate as ik
    from .parallel import WorkerPool

    a = [wp.zeros(1, dtype=wp.vec3) for _ in range(3)]
    w = wp.zeros(1, dtype=float)
    args = [a[0], a[1], a[2], w, wp.vec3(0.0, 0.0, 0.0), 1.0, 1e-5]
    rec = wp.launch(ik.integrate_semi_implicit_euler, dim=1, inputs=args, record_cmd=True)
    res = {
        "wp.launch": _median_call_us(lambda: wp.launch(ik.integrate_semi_implicit_euler, dim=1, inputs=args), 2000,
                                     repeats),
        "recorded": _median_call_us(rec.launch, 2000, repeats),
    }
    pool = WorkerPool(os.cpu_count() or 1)
    jobs = [None] * pool.size
    res["pool fork-join"] = _median_call_us(lambda: pool.run(jobs), 2000, repeats)
    pool.close()
    return res


# -- bench step ---------------------------------------------------------------------
def bench_step(spacings=(SPACING_20K, SPACING_50K), repeats: int = 5, threads=None, out=print) -> list[dict]:
    """The full substep per stage at each tissue spacing, one thread and ``threads``."""
    from .parallel import resolve_threads

    if repeats < 3:
        raise ValueError(f"repeats must be at least 3, got {repeats!r}")
    wp.init()
    nthreads = resolve_threads(threads)
    _header(out, "step", repeats)
    rows = []
    for spacing in spacings:
        worlds = {t: press_world([f"bodies.tissue.spacing={spacing}"], threads=t) for t in sorted({1, nthreads})}
        sims = [w.simulator for w in worlds.values()]
        nv = sum(b.num_vertices for b in sims[0].bodies)
        ns = sum(b.num_springs for b in sims[0].bodies)
        substeps = max(20, int(2.0e6 / nv))
        for sim in sims:
            sim.step(WARM_SUBSTEPS)  # warm: loads modules, records launches, starts the pool, touches
        medians = _timed_runs(sims, substeps, repeats)
        legacy = worlds[1].simulator
        t_legacy = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(substeps):
                _legacy_substep(legacy)
            t_legacy.append((time.perf_counter() - t0) / substeps)
        contacts = int(medians[0]["contacts"])
        base = medians[0]["total"]
        for t, m in zip(worlds, medians):
            rows.append({"spacing": spacing, "vertices": nv, "springs": ns, "threads": t, "contacts": contacts,
                         "ms": 1e3 * m["total"], "ns_per_vertex": 1e9 * m["total"] / nv,
                         "springs_ms": 1e3 * m.get("springs", 0.0), "collision_ms": 1e3 * m.get("collision", 0.0),
                         "integrate_ms": 1e3 * m.get("integrate", 0.0), "drivers_ms": 1e3 * m.get("drivers", 0.0),
                         "speedup": base / m["total"], "legacy_ms": 1e3 * statistics.median(t_legacy)})
        for w in worlds.values():
            w.simulator.close()
    out("ms per substep (springs: with T > 1 the whole force phase, the collision overlapped on thread 0)")
    out(f"{'spacing':>8} {'vertices':>9} {'springs':>8} {'contacts':>8} {'T':>3} {'ms/sub':>8} {'ns/vert':>8} "
        f"{'springs':>8} {'collide':>8} {'integr':>8} {'drivers':>8} {'speedup':>8} {'wp.launch':>9}")
    for r in rows:
        legacy = f"{r['legacy_ms']:9.3f}" if r["threads"] == 1 else f"{'':>9}"
        out(f"{r['spacing']:8.4f} {r['vertices']:9d} {r['springs']:8d} {r['contacts']:8d} {r['threads']:3d} "
            f"{r['ms']:8.3f} {r['ns_per_vertex']:8.1f} {r['springs_ms']:8.3f} {r['collision_ms']:8.3f} "
            f"{r['integrate_ms']:8.3f} {r['drivers_ms']:8.3f} {r['speedup']:8.2f} {legacy}")
    out("wp.launch: the same one-thread substep launching every kernel with wp.launch (before recorded launches)")
    lo = launch_overhead(repeats)
    out("launch overhead [us]: " + ", ".join(f"{k} {v:.2f}" for k, v in lo.items())
        + f" (the threaded substep does 2 fork-joins)")
    return rows


# -- bench scaling ------------------------------------------------------------------
def bench_scaling(sizes=(10_000, 30_000, 100_000, 300_000), repeats: int = 3, threads=None, out=print) -> list[dict]:
    """ns per vertex per substep as the tissue slab widens (1M: pass it in ``sizes``)."""
    from .parallel import resolve_threads

    if repeats < 3:
        raise ValueError(f"repeats must be at least 3, got {repeats!r}")
    wp.init()
    nthreads = resolve_threads(threads)
    _header(out, "scaling", repeats)
    rows = []
    for n in sizes:
        size = tissue_size_for(int(n))
        t0 = time.perf_counter()
        worlds = {t: press_world([f"bodies.tissue.size=[{size:.6f}, {size:.6f}, 0.03]"], threads=t)
                  for t in sorted({1, nthreads})}
        build = (time.perf_counter() - t0) / len(worlds)
        sims = [w.simulator for w in worlds.values()]
        nv = sum(b.num_vertices for b in sims[0].bodies)
        substeps = max(3, min(100, int(2.0e6 / nv)))
        for sim in sims:
            sim.step(3)
        medians = _timed_runs(sims, substeps, repeats)
        rows.append({"contacts": int(medians[0]["contacts"]), "target": int(n), "vertices": nv, "springs": sum(b.num_springs for b in sims[0].bodies),
                     "substeps": substeps, "build_s": build,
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


# -- bench peer ---------------------------------------------------------------------
class NewtonUnavailable(RuntimeError):
    pass


def _import_newton():
    wp.config.enable_backward = False  # before Newton's modules are created
    try:
        import newton  # noqa: F401
        import newton.solvers  # noqa: F401
    except Exception as e:  # ImportError, or a Newton that does not load here
        raise NewtonUnavailable(f"cannot import newton ({type(e).__name__}: {e}); pip install 'voxcol[bench]'") from e
    return newton


class NewtonPress:
    """The press's lattices in Newton: one particle per vertex (radius ``radius_factor``
    times the spacing), the same linear springs (k, c, rest length), masses, fixed and
    driven vertices (mass 0, the driven ones moved by the same kernel as voxcol's
    driver), SolverSemiImplicit with particle-particle contact (k = the press's contact
    stiffness, its damping, no friction), no triangles, no gravity, the same dt."""

    def __init__(self, world, radius_factor: float = 0.4):
        newton = _import_newton()
        sim = world.simulator
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        self.offsets = {}
        driven = []
        for name, body in world.bodies.items():
            off = len(builder.particle_q)
            self.offsets[name] = off
            x = body.positions.numpy().astype(np.float64)
            m = body.masses_np.copy()
            m[body.inv_masses.numpy() == 0.0] = 0.0
            r = radius_factor * body.spacing
            builder.add_particles([tuple(p) for p in x], [(0.0, 0.0, 0.0)] * len(x), m.tolist(), [r] * len(x))
            pairs = body.spring_pairs_np.astype(np.int64) + off
            builder.spring_indices.extend(pairs.ravel().tolist())
            builder.spring_stiffness.extend(body.springs.stiffness.numpy().astype(float).tolist())
            builder.spring_damping.extend(body.springs.damping.numpy().astype(float).tolist())
            builder.spring_control.extend([0.0] * len(pairs))
            builder.spring_rest_length.extend(body.springs.rest_length.numpy().astype(float).tolist())
        for drv in world.drivers.values():
            if hasattr(drv, "path"):
                driven.append(drv)
        self.model = model = builder.finalize(device="cpu")
        col = next(iter(world.collisions.values()))
        model.particle_ke = float(col.eliminator.stiffness)
        model.particle_kd = float(getattr(col.eliminator, "damping", 0.0))
        model.particle_kf = 0.0
        model.particle_mu = 0.0
        model.particle_cohesion = 0.0
        self.solver = newton.solvers.SolverSemiImplicit(model)
        self.state_0, self.state_1 = model.state(), model.state()
        self.control = model.control()
        self.dt = sim.dt
        self.time = 0.0
        self.steps = 0
        from .kernels import integrate as ik

        self._drive_kernel = ik.drive_translation
        self.drivers = []
        for drv in driven:
            idx = drv.indices.numpy() + self.offsets[drv.body.name]
            rest = model.particle_q.numpy()
            self.drivers.append((drv.path, wp.array(idx.astype(np.int32), dtype=wp.int32),
                                 wp.array(rest, dtype=wp.vec3)))

    def step(self, substeps: int):
        for _ in range(substeps):
            self.state_0.clear_forces()
            self.solver.step(self.state_0, self.state_1, self.control, None, self.dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            t0 = self.time
            self.steps += 1
            self.time = self.steps * self.dt
            for path, idx, rest in self.drivers:
                d1, d0 = path.displacement(self.time), path.displacement(t0)
                wp.launch(self._drive_kernel, dim=idx.shape[0],
                          inputs=[idx, rest, wp.vec3(*d1), wp.vec3(*((d1 - d0) / self.dt))],
                          outputs=[self.state_0.particle_q, self.state_0.particle_qd])

    def load_state(self, world):
        """Copy voxcol's positions and velocities into the Newton state."""
        for name, body in world.bodies.items():
            off = self.offsets[name]
            n = body.num_vertices
            wp.copy(self.state_0.particle_q, body.positions, dest_offset=off, count=n)
            wp.copy(self.state_0.particle_qd, body.velocities, dest_offset=off, count=n)

    def contact_stage(self):
        """Newton's particle contact alone: the hash grid build and the contact forces."""
        from newton._src.solvers.semi_implicit.kernels_contact import eval_particle_contact_forces

        model, state = self.model, self.state_0
        state.clear_forces()
        model.particle_grid.build(state.particle_q, radius=model.particle_max_radius * 2.0 + model.particle_cohesion)
        eval_particle_contact_forces(model, state, state.particle_f)


def bench_peer(spacing: float = SPACING_20K, repeats: int = 5, threads=None, out=print) -> dict | None:
    """voxcol against Newton on the same press; prints why not when Newton is missing."""
    from .parallel import resolve_threads

    if repeats < 3:
        raise ValueError(f"repeats must be at least 3, got {repeats!r}")
    try:
        _import_newton()
    except NewtonUnavailable as e:
        out(f"voxcol bench peer: skipped: {e}")
        return None
    wp.init()
    nthreads = resolve_threads(threads)
    _header(out, "peer", repeats)
    # The peer has plain linear springs only: give voxcol's tissue the same physics
    # (no cubic fat, no cell volume term), so both sides do the same work.
    same_physics = [f"bodies.tissue.spacing={spacing}", "materials.fat.law=linear",
                    "materials.fat.poisson_ratio=0.25", "materials.skin.poisson_ratio=0.25"]
    worlds = {t: press_world(same_physics, threads=t) for t in sorted({1, nthreads})}
    w1 = worlds[1]
    t0 = time.perf_counter()
    try:
        peer = NewtonPress(w1)
        peer.step(3)  # compiles Newton's kernels
    except Exception as e:  # a Newton that cannot run here
        out(f"voxcol bench peer: skipped: Newton failed on the CPU ({type(e).__name__}: {e})")
        return None
    newton_build = time.perf_counter() - t0
    nv = sum(b.num_vertices for b in w1.simulator.bodies)
    substeps = max(20, int(2.0e6 / nv))
    sims = [w.simulator for w in worlds.values()]
    for sim in sims:
        sim.step(WARM_SUBSTEPS)
    peer.step(WARM_SUBSTEPS - 3)
    ours = _timed_runs(sims, substeps, repeats)
    t_newton = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        peer.step(substeps)
        t_newton.append((time.perf_counter() - t0) / substeps)
    newton_ms = 1e3 * statistics.median(t_newton)

    # The contact stages alone, on identical points: voxcol's state copied into Newton.
    col = w1.collisions["press"]
    for _ in range(500):  # a state with contacts
        if col.num_contacts:
            break
        w1.simulator.step(1)
    peer.load_state(w1)
    ours_contact = _median_call_us(col.apply, 50, repeats) / 1e3  # [ms]
    newton_contact = _median_call_us(peer.contact_stage, 50, repeats) / 1e3
    newton_pairs_hint = int(np.count_nonzero(np.linalg.norm(peer.state_0.particle_f.numpy(), axis=1) > 0))
    opts = {m: wp.get_module(m).options.get("enable_backward") for m in
            ("newton._src.solvers.semi_implicit.kernels_particle", "newton._src.solvers.semi_implicit.kernels_contact")}
    out(f"{nv} vertices, {sum(b.num_springs for b in w1.simulator.bodies)} springs, dt {w1.simulator.dt:.3g} s, "
        f"{substeps} substeps a run; Newton model built in {newton_build:.1f} s; Newton enable_backward {opts}")
    out(f"{'':28} {'ms/substep':>10} {'ns/vertex':>10} {'Newton/this':>11}")
    for t, m in zip(worlds, ours):
        out(f"{'voxcol T=' + str(t):28} {1e3 * m['total']:10.3f} {1e9 * m['total'] / nv:10.1f} "
            f"{newton_ms / (1e3 * m['total']):11.2f}")
    out(f"{'Newton SemiImplicit':28} {newton_ms:10.3f} {1e6 * newton_ms / nv:10.1f} {1.0:11.2f}")
    out(f"contact stage alone on identical points [ms]: voxcol {ours_contact:.3f} ({col.num_contacts} pairs, "
        f"B's {len(col.body_b.surface_vertices_np)} surface vertices queried), Newton {newton_contact:.3f} "
        f"(hash grid over all {nv} particles, {newton_pairs_hint} particles feel a contact); "
        f"Newton/voxcol {newton_contact / ours_contact:.2f}")
    for w in worlds.values():
        w.simulator.close()
    return {"vertices": nv, "ours_ms": [1e3 * m["total"] for m in ours], "newton_ms": newton_ms,
            "contact_ms": (ours_contact, newton_contact)}


def run(what: str, *, sizes=None, repeats: int = 5, threads=None, out=print):
    """Entry point of ``voxcol bench step|scaling|peer``."""
    wp.config.log_level = wp.LOG_WARNING
    if what == "step":
        return bench_step(repeats=repeats, threads=threads, out=out)
    if what == "scaling":
        return bench_scaling(sizes=sizes or (10_000, 30_000, 100_000, 300_000), repeats=max(3, repeats),
                             threads=threads, out=out)
    if what == "peer":
        return bench_peer(repeats=repeats, threads=threads, out=out)
    raise ValueError(f"unknown benchmark {what!r}")
