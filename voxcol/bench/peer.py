"""``voxcol bench peer``: the cylinder_press lattices and contact in Newton
(``pip install newton``, SolverSemiImplicit with particle contact), timed in the same
run as voxcol, and the two contact stages alone on identical point sets.

Every number is the median of ``repeats`` (>= 3) timed runs after a warm-up in
contact (``common.IN_CONTACT``).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import warp as wp

from .common import (SPACING_20K, STEP_WORLD, WARM_SUBSTEPS, check_repeats, header, median_call_us, press_world,
                     timed_runs)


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
        from ..kernels import integrate as ik

        sim = world.simulator
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        self.offsets = {}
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
        driven = [drv for drv in world.drivers.values() if hasattr(drv, "path")]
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
        self.drive_kernel = ik.drive_translation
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
                wp.launch(self.drive_kernel, dim=idx.shape[0],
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
        """Newton's particle contact alone: the hash grid build and the contact forces.
        Newton 1.8 has this stage only inside SolverSemiImplicit.step, so it is called
        from the solver's own (internal) kernels module."""
        from newton._src.solvers.semi_implicit.kernels_contact import eval_particle_contact_forces

        model, state = self.model, self.state_0
        state.clear_forces()
        model.particle_grid.build(state.particle_q, radius=model.particle_max_radius * 2.0 + model.particle_cohesion)
        eval_particle_contact_forces(model, state, state.particle_f)


def bench_peer(spacing: float = SPACING_20K, repeats: int = 5, threads=None, out=print) -> dict | None:
    """voxcol against Newton on the same press; prints why not when Newton is missing."""
    from ..parallel import resolve_threads

    check_repeats(repeats)
    try:
        _import_newton()
    except NewtonUnavailable as e:
        out(f"voxcol bench peer: skipped: {e}")
        return None
    wp.init()
    nthreads = resolve_threads(threads)
    header(out, "peer", repeats)
    # The peer has plain linear springs only: give voxcol's tissue the same physics
    # (no cubic fat, no cell volume term), so both sides do the same work.
    same_physics = [f"bodies.tissue.spacing={spacing}", "materials.fat.law=linear",
                    "materials.fat.poisson_ratio=0.25", "materials.skin.poisson_ratio=0.25"]
    worlds = {t: press_world(same_physics, threads=t, **STEP_WORLD) for t in sorted({1, nthreads})}
    w1 = worlds[1]
    t0 = time.perf_counter()
    try:
        peer = NewtonPress(w1)
        peer.step(3)  # compiles Newton's kernels
    except Exception as e:  # a Newton that cannot run here
        out(f"voxcol bench peer: skipped: Newton failed on the CPU ({type(e).__name__}: {e})")
        for w in worlds.values():
            w.simulator.close()
        return None
    newton_build = time.perf_counter() - t0
    nv = sum(b.num_vertices for b in w1.simulator.bodies)
    substeps = max(20, int(2.0e6 / nv))
    sims = [w.simulator for w in worlds.values()]
    for sim in sims:
        sim.step(WARM_SUBSTEPS)
    peer.step(WARM_SUBSTEPS - 3)
    ours = timed_runs(sims, substeps, repeats)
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
    ours_contact = median_call_us(col.apply, 50, repeats) / 1e3  # [ms]
    newton_contact = median_call_us(peer.contact_stage, 50, repeats) / 1e3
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
