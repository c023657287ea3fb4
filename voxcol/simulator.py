"""The substep loop: spring forces, contact forces, integration, drivers."""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from . import _checks
from .body import Body
from .model import model_of
from .kernels import cells as cell_kernels
from .kernels import integrate as integrate_kernels
from .kernels import springs as spring_kernels
from .parallel import WorkerPool, resolve_threads, split_range

# Below these sizes a body's springs (vertices) are not split over threads: each
# piece would cost a launch (a few us) for less work than that saves.
MIN_SPLIT_SPRINGS = 4096
MIN_SPLIT_VERTICES = 1024
# The simulator's estimate of the serial work of thread 0 in the force phase, in
# units of one spring evaluation (about 10 ns on one core): it decides how many
# springs thread 0 takes besides the collisions. Fixed numbers, never timings, so
# the split (and with it every sum) is the same in every run.
COLLISION_COST = 20000  # per collision pair: ~12 launches
COLLISION_COST_PER_SURFACE_VERTEX = 2
FORCE_TERM_COST = 3000


@dataclass(frozen=True)
class StabilityLimit:
    """The explicit time-step bound and where it binds."""

    dt_max: float  # largest stable dt [s]
    body: str  # the body whose vertex binds
    vertex: int  # that vertex
    omega_squared: float  # Gershgorin bound on the largest eigenvalue of M^-1 K there [1/s^2]
    damping_rate: float  # Gershgorin bound on M^-1 C there [1/s]


def body_stiffness_bounds(body: Body) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex Gershgorin sums (sum of 2*k_t, sum of 2*c) over the springs at each vertex.

    k_t is each spring's tangent stiffness at the largest strain its material allows
    in the run (``Material.strain_limit``) [N/m]; c its damping [N*s/m]. A spring's
    3x3 blocks k*n*n^T give a row sum of at most k in the diagonal and k off it, hence 2k.
    """
    pairs = body.spring_pairs_np
    k = body.springs.stiffness.numpy().astype(np.float64) * body.spring_tangent_factor_np
    c = body.springs.damping.numpy().astype(np.float64)
    n = body.num_vertices
    ks = np.bincount(pairs[:, 0], weights=2 * k, minlength=n) + np.bincount(pairs[:, 1], weights=2 * k, minlength=n)
    cs = np.bincount(pairs[:, 0], weights=2 * c, minlength=n) + np.bincount(pairs[:, 1], weights=2 * c, minlength=n)
    return ks + body.cell_stiffness_bound_np, cs


class CellVolumeTerm:
    """The cell volume stiffness of one body (``voxcol.kernels.cells``), as a force term."""

    def __init__(self, body: Body):
        self.body = body

    def apply_forces(self):
        b = self.body
        wp.launch(cell_kernels.accumulate_cell_volume_forces, dim=b.num_volume_cells,
                  inputs=[b.cells, b.positions], outputs=[b.forces], device=b.device)


def stable_dt(omega_squared, damping_rate):
    """Largest dt [s] for which symplectic Euler keeps x'' = -w^2 x - b x' bounded.

    The step matrix has determinant 1 - b*dt and trace 2 - b*dt - w^2*dt^2; the Jury
    conditions give w^2*dt^2 + 2*b*dt < 4, whose root is (sqrt(b^2 + 4 w^2) - b)/w^2
    (2/w without damping).
    """
    w2 = np.asarray(omega_squared, dtype=np.float64)
    b = np.asarray(damping_rate, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = np.where(w2 > 0.0, (np.sqrt(b * b + 4.0 * w2) - b) / np.where(w2 > 0, w2, 1.0),
                      np.where(b > 0.0, 2.0 / np.where(b > 0, b, 1.0), np.inf))
    return dt


class Simulator:
    """Steps bodies, their collisions and drivers with semi-implicit Euler.

    bodies: the Body objects; collisions: objects with ``apply()`` (adds contact
    forces into the bodies' ``forces``) and optionally ``stability_stiffness()``;
    drivers: objects with ``apply(t0, t1)`` called after each substep, and
    optionally ``apply_forces()`` called in the force phase (fill pressure);
    force_terms: other objects with ``apply_forces()`` (walls);
    dt: substep [s]; gravity [m/s^2];
    damping: global mass-proportional damping rate [1/s]. A dt above the explicit
    stability limit is refused unless ``check_stability`` is False.

    threads: CPU threads a substep uses: None or 0 for every core (``os.cpu_count()``),
    1 for one launch per kernel on the calling thread. With T > 1 the springs of each
    large body are split into T contiguous ranges, thread 0 (the caller) also runs
    the collisions and force terms, threads 1..T-1 write their spring forces into
    private buffers, and the integration sums them in a fixed order over vertex
    ranges (see ``voxcol.parallel``): every run with the same T gives bit-identical
    results, and T threads agree with one to float rounding. On CUDA there is one
    launch per kernel and ``threads`` is ignored (``self.threads`` is 1).
    After a substep ``body.forces`` holds the total force [N] the step used.

    profile: set to a dict to have ``substep`` add the seconds of each stage to it
    (keys "springs", "collision", "integrate", "drivers"; with T > 1 "springs" is the
    whole force phase, collisions overlapped, and "collision" thread 0's part of it).
    """

    def __init__(
        self,
        bodies: Sequence[Body],
        collisions: Sequence = (),
        drivers: Sequence = (),
        force_terms: Sequence = (),
        *,
        dt: float,
        gravity=(0.0, 0.0, -9.81),
        damping: float = 0.0,
        check_stability: bool = True,
        threads: int | None = None,
    ):
        self.model = model_of(bodies)
        self.bodies = self.model.bodies
        self.collisions = list(collisions)
        self.drivers = list(drivers)
        self.force_terms = ([CellVolumeTerm(b) for b in self.bodies if b.cells is not None] + list(force_terms)
                            + [d for d in self.drivers if hasattr(d, "apply_forces")])
        self.dt = _checks.positive("dt", dt)
        self.gravity = _checks.vector3("gravity", gravity)
        self.damping = _checks.non_negative("damping", damping)
        self.time = 0.0
        self.substeps_done = 0
        self._decay = math.exp(-self.damping * self.dt)
        requested = resolve_threads(threads)
        on_cpu = all(b.device.is_cpu for b in self.bodies)
        self.threads = requested if on_cpu else 1
        self.profile: dict | None = None
        self._pool: WorkerPool | None = None
        self._plan: _Plan | None = None
        if check_stability:
            limit = self.stability_limit()
            if self.dt > limit.dt_max:
                raise ValueError(
                    f"dt={self.dt:.4g} s is above the explicit stability limit {limit.dt_max:.4g} s "
                    f"(Gershgorin bound at body {limit.body!r} vertex {limit.vertex}); "
                    f"use dt <= {limit.dt_max:.4g} s, more substeps, or softer springs/contacts")

    def stability_limit(self) -> StabilityLimit:
        """Gershgorin bound on the explicit step, springs and contacts included.

        Per free vertex i: w_i^2 = (sum 2 k_t + contact) / m_i, b_i = (sum 2 c) / m_i,
        dt_i from ``stable_dt``; global damping only shrinks velocities and is left out.
        Contacts add 2 * k_contact * partners (and 2 * c_contact * partners to the
        damping) to every surface vertex of both bodies of a pair, partners being the
        collision's estimate of a vertex's neighbours; cell volume terms add their
        Hessian's row bound (``Body.cell_stiffness_bound_np``).
        """
        best = None
        for body in self.bodies:
            ks, cs = body_stiffness_bounds(body)
            for term in self.collisions + self.force_terms:
                touched = (getattr(term, "body_a", None), getattr(term, "body_b", None), getattr(term, "body", None))
                if not hasattr(term, "stability_stiffness") or not any(body is t for t in touched):
                    continue
                k_contact, partners = term.stability_stiffness()
                ks[body.surface_vertices_np] += 2.0 * k_contact * partners
                if hasattr(term, "stability_damping"):
                    c_contact, partners = term.stability_damping()
                    cs[body.surface_vertices_np] += 2.0 * c_contact * partners
            free = body.inv_masses.numpy() > 0.0
            if not np.any(free):
                continue
            w2 = ks / body.masses_np
            b = cs / body.masses_np
            dt = np.where(free, stable_dt(w2, b), np.inf)
            i = int(np.argmin(dt))
            if best is None or dt[i] < best.dt_max:
                best = StabilityLimit(float(dt[i]), body.name, i, float(w2[i]), float(b[i]))
        if best is None:
            return StabilityLimit(math.inf, "", -1, 0.0, 0.0)
        return best

    # -- the substep ------------------------------------------------------------
    def _signature(self) -> tuple:
        sig = [self.dt, self.damping, self.gravity]
        for b in self.bodies:
            sig += (id(b.positions), id(b.velocities), id(b.forces), id(b.external_forces), id(b.inv_masses),
                    id(b.springs))
        return tuple(sig)

    def _plan_now(self) -> "_Plan":
        sig = self._signature()
        plan = self._plan
        if plan is None or plan.signature != sig:
            self._decay = math.exp(-self.damping * self.dt)
            if self.threads > 1 and self._pool is None:
                self._pool = WorkerPool(self.threads)
            plan = self._plan = _Plan(self, sig)
        return plan

    def substep(self):
        """One time step dt: forces at the current state, then symplectic Euler."""
        plan = self._plan_now()
        prof = self.profile
        if prof is None:
            if plan.serial:
                plan.forces_job(0)
                plan.integrate_job(0)
            else:
                self._pool.run(plan.forces_jobs)
                self._pool.run(plan.integrate_jobs)
        else:
            t0 = _time.perf_counter()
            if plan.serial:
                plan.forces_job(0)
            else:
                self._pool.run(plan.forces_jobs)
            t1 = _time.perf_counter()
            if plan.serial:
                plan.integrate_job(0)
            else:
                self._pool.run(plan.integrate_jobs)
            t2 = _time.perf_counter()
            forces = (t1 - t0) - (plan.collision_seconds if plan.serial else 0.0)
            prof["springs"] = prof.get("springs", 0.0) + forces
            prof["collision"] = prof.get("collision", 0.0) + plan.collision_seconds
            prof["integrate"] = prof.get("integrate", 0.0) + (t2 - t1)
        if prof is not None:
            t2 = _time.perf_counter()
        t0 = self.time
        self.substeps_done += 1
        self.time = self.substeps_done * self.dt
        for drv in self.drivers:
            drv.apply(t0, self.time)
        if prof is not None:
            prof["drivers"] = prof.get("drivers", 0.0) + (_time.perf_counter() - t2)

    def step(self, substeps: int = 1):
        """Advance ``substeps`` time steps."""
        for _ in range(_checks.positive_int("substeps", substeps)):
            self.substep()

    def close(self) -> None:
        """Stop the worker threads (they also stop when the simulator is dropped)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        self._plan = None


class _Plan:
    """The recorded launches of one substep, per thread, for the simulator's state.

    Built on the first substep and again whenever a body's arrays, dt, damping or
    gravity change (``Simulator._signature``). Recorded launches (``record_cmd``)
    skip the argument packing of ``wp.launch``: about 2-4 us each instead of 15-20.
    """

    def __init__(self, sim: Simulator, signature: tuple):
        self.signature = signature
        self.sim = sim
        T = sim.threads
        self.serial = T == 1
        self.collision_seconds = 0.0
        g = wp.vec3(*sim.gravity)
        decay, dt = sim._decay, sim.dt
        self.copies = [(b.forces, b.external_forces) for b in sim.bodies]
        springs: list[list] = [[] for _ in range(T)]
        integrate: list[list] = [[] for _ in range(T)]
        self.partials = {}
        self.spring_ranges = {}
        share: dict[str, list[tuple[int, int]]] = {}  # springs per thread, by body (threaded)

        if self.serial:
            for b in sim.bodies:
                if b.num_springs:
                    springs[0].append(wp.launch(
                        spring_kernels.accumulate_spring_forces, dim=b.num_springs,
                        inputs=[b.springs, b.positions, b.velocities], outputs=[b.forces],
                        device=b.device, record_cmd=True))
                integrate[0].append(wp.launch(
                    integrate_kernels.integrate_semi_implicit_euler, dim=b.num_vertices,
                    inputs=[b.positions, b.velocities, b.forces, b.inv_masses, g, decay, dt],
                    device=b.device, record_cmd=True))
        else:
            # Force phase: thread 0's serial work first, then the springs, small
            # bodies whole to the least-loaded thread, large ones split to even out.
            load = np.zeros(T)
            for col in sim.collisions:
                na = len(getattr(col.body_a, "surface_vertices_np", ()))
                nb = len(getattr(col.body_b, "surface_vertices_np", ()))
                load[0] += COLLISION_COST + COLLISION_COST_PER_SURFACE_VERTEX * (na + nb)
            load[0] += FORCE_TERM_COST * len(sim.force_terms)
            load[0] += sum(b.num_vertices for b in sim.bodies) / 8.0  # the copies
            order = sorted(range(len(sim.bodies)), key=lambda k: sim.bodies[k].num_springs)
            for k in order:
                b = sim.bodies[k]
                ns = b.num_springs
                if ns == 0:
                    continue
                if ns < MIN_SPLIT_SPRINGS:
                    t = int(np.argmin(load))
                    ranges = [(0, 0)] * T
                    ranges[t] = (0, ns)
                    load[t] += ns
                else:
                    target = (load.sum() + ns) / T
                    w = np.maximum(target - load, 0.0)
                    ranges = split_range(ns, w)
                    load += [hi - lo for lo, hi in ranges]
                share[b.name] = ranges
            for b in sim.bodies:
                ranges = share.get(b.name)
                if ranges is None:
                    continue
                self.spring_ranges[b.name] = ranges
                # Cell volume terms split evenly and write into the same private rows.
                cell_ranges = split_range(b.num_volume_cells, [1.0] * T) if b.cells is not None else [(0, 0)] * T
                rows = [t for t in range(1, T) if ranges[t][1] > ranges[t][0] or cell_ranges[t][1] > cell_ranges[t][0]]
                partials = wp.zeros((len(rows), b.num_vertices), dtype=wp.vec3, device=b.device) if rows else None
                self.partials[b.name] = partials
                for t, (lo, hi) in enumerate(ranges):
                    if hi <= lo:
                        continue
                    out = b.forces if t == 0 else partials[rows.index(t)]
                    springs[t].append(wp.launch(
                        spring_kernels.accumulate_spring_forces, dim=hi - lo,
                        inputs=[_spring_slice(b.springs, lo, hi), b.positions, b.velocities], outputs=[out],
                        device=b.device, record_cmd=True))
                for t, (lo, hi) in enumerate(cell_ranges):
                    if hi <= lo:
                        continue
                    out = b.forces if t == 0 else partials[rows.index(t)]
                    springs[t].append(wp.launch(
                        cell_kernels.accumulate_cell_volume_forces, dim=hi - lo,
                        inputs=[_cell_slice(b.cells, lo, hi), b.positions], outputs=[out],
                        device=b.device, record_cmd=True))
            # Integration: large bodies split evenly by vertex range, small ones whole.
            iload = np.zeros(T)
            for b in sim.bodies:
                n = b.num_vertices
                if n >= MIN_SPLIT_VERTICES:
                    vranges = split_range(n, [1.0] * T)
                else:
                    t = int(np.argmin(iload))
                    vranges = [(0, 0)] * T
                    vranges[t] = (0, n)
                iload += [hi - lo for lo, hi in vranges]
                partials = self.partials.get(b.name)
                for t, (lo, hi) in enumerate(vranges):
                    if hi <= lo:
                        continue
                    if partials is None:
                        integrate[t].append(wp.launch(
                            integrate_kernels.integrate_semi_implicit_euler, dim=hi - lo,
                            inputs=[b.positions[lo:hi], b.velocities[lo:hi], b.forces[lo:hi], b.inv_masses[lo:hi],
                                    g, decay, dt], device=b.device, record_cmd=True))
                    else:
                        integrate[t].append(wp.launch(
                            integrate_kernels.integrate_with_partials, dim=hi - lo,
                            inputs=[b.positions[lo:hi], b.velocities[lo:hi], b.forces[lo:hi], partials[:, lo:hi],
                                    b.inv_masses[lo:hi], g, decay, dt], device=b.device, record_cmd=True))
        self.springs = springs
        self.integrate = integrate
        # Threaded, the cell volume terms ride with the springs (above), not as terms.
        self.force_terms = [term for term in sim.force_terms
                            if self.serial or not isinstance(term, CellVolumeTerm) or term.body.name not in share]
        self.forces_jobs = [lambda t=t: self.forces_job(t) for t in range(T)]
        self.integrate_jobs = [lambda t=t: self.integrate_job(t) for t in range(T)]

    def forces_job(self, t: int) -> None:
        """The force phase of thread t: thread 0 copies the external loads, runs the
        springs (serial: first, as one launch per body) and the collisions and force
        terms (threaded: those first, while the other threads run their springs)."""
        if t:
            for launch in self.springs[t]:
                launch.launch()
            return
        sim = self.sim
        for dst, src in self.copies:
            wp.copy(dst, src)
        if self.serial:
            for launch in self.springs[0]:
                launch.launch()
        timed = sim.profile is not None
        if timed:
            c0 = _time.perf_counter()
        for col in sim.collisions:
            col.apply()
        for term in self.force_terms:
            term.apply_forces()
        if timed:
            self.collision_seconds = _time.perf_counter() - c0
        if not self.serial:
            for launch in self.springs[0]:
                launch.launch()

    def integrate_job(self, t: int) -> None:
        for launch in self.integrate[t]:
            launch.launch()


def _cell_slice(cells, lo: int, hi: int):
    """A Cells struct viewing cells lo..hi-1 of ``cells``."""
    c = cell_kernels.Cells()
    c.corners = cells.corners[lo:hi]
    c.rest_volume = cells.rest_volume[lo:hi]
    c.modulus = cells.modulus[lo:hi]
    return c


def _spring_slice(springs, lo: int, hi: int):
    """A Springs struct viewing springs lo..hi-1 of ``springs``."""
    s = spring_kernels.Springs()
    s.pairs = springs.pairs[lo:hi]
    s.rest_length = springs.rest_length[lo:hi]
    s.stiffness = springs.stiffness[lo:hi]
    s.damping = springs.damping[lo:hi]
    s.law = springs.law[lo:hi]
    s.law_params = springs.law_params[lo:hi]
    return s
