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
from .kernels import integrate as integrate_kernels
from .parallel import CELL_COST_IN_SPRINGS, WorkerPool, resolve_threads, spring_cuts, split_range
from .terms import CellVolumeTerm, ForceTerm, SpringTerm

# Below this size the integration is not split over threads: each piece would cost
# a launch (a few us) for less work than that saves.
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

    bodies: the Body objects (joined into one ``voxcol.model.Model``: their arrays
    become views of its global arrays); collisions: ``voxcol.Collision`` pairs;
    drivers: objects with ``apply(t0, t1)`` called after each substep, whose
    ``force_terms()`` (a fill pressure) join the terms; force_terms: other
    ``voxcol.terms.ForceTerm`` objects (walls). ``terms`` is the step's list: the
    springs, the collisions, the cell volume terms, then the other terms;
    ``observers``: objects whose ``sample()`` runs after each force evaluation
    (explicit) or at the end of each step (implicit), e.g. a ContactForceMeter;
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
        observers: Sequence = (),
    ):
        bodies = list(bodies)
        fresh = not bodies or bodies[0].model is None
        self.model = model_of(bodies)
        self._joined_here = fresh  # a refused simulator (here or in a subclass) detaches what it joined
        try:
            self._set_up(collisions, drivers, force_terms, dt=dt, gravity=gravity, damping=damping,
                         check_stability=check_stability, threads=threads, observers=observers)
        except BaseException:
            if fresh:  # a refused simulator leaves its bodies free for the next try
                self.model.detach()
            raise

    def _set_up(self, collisions, drivers, force_terms, *, dt, gravity, damping, check_stability, threads,
                observers):
        self.bodies = self.model.bodies
        self.collisions = list(collisions)
        self.drivers = list(drivers)
        for term in list(self.collisions) + list(force_terms):
            if not isinstance(term, ForceTerm):
                raise TypeError(f"collisions and force_terms must be voxcol.terms.ForceTerm objects, got "
                                f"{type(term).__name__} (a measurement such as a ContactForceMeter goes in observers)")
        self.spring_term = SpringTerm(self.model)
        self.cell_term = CellVolumeTerm(self.model) if self.model.cells is not None else None
        # Terms after the springs and collisions, in the order they add their forces.
        self.force_terms = (([self.cell_term] if self.cell_term else []) + list(force_terms)
                            + [t for d in self.drivers for t in d.force_terms()])
        self.terms = [self.spring_term] + self.collisions + self.force_terms
        self.observers: list = list(observers)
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
            ks, cs = self.stability_rows(body)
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

    def stability_rows(self, body: Body) -> tuple[np.ndarray, np.ndarray]:
        """Per vertex of ``body``: the Gershgorin row sums of every term, stiffness
        [N/m] and damping [N*s/m] (``ForceTerm.stability_rows``)."""
        ks, cs = np.zeros(body.num_vertices), np.zeros(body.num_vertices)
        for term in self.terms:
            rows = term.stability_rows(body)
            if rows is not None:
                ks += rows[0]
                cs += rows[1]
        return ks, cs

    def energy(self) -> float:
        """Potential energy [J] of every term at the current state, plus gravity's
        -sum m g . x (kinetic energy left out)."""
        m = self.model
        x = m.positions.numpy().astype(np.float64)
        gravity = -float(np.dot(m.masses.numpy().astype(np.float64) @ x, np.asarray(self.gravity)))
        return gravity + sum(term.energy() for term in self.terms)

    # -- the substep ------------------------------------------------------------
    def _signature(self) -> tuple:
        m = self.model
        return (self.dt, self.damping, self.gravity, id(m.positions), id(m.velocities), id(m.forces),
                id(m.external_forces), id(m.inv_masses), id(m.springs))

    def _plan_now(self) -> "_Plan":
        sig = self._signature()
        plan = self._plan
        if plan is None or plan.signature != sig:
            self._decay = math.exp(-self.damping * self.dt)
            if self.threads > 1 and self._pool is None:
                self._pool = WorkerPool(self.threads)
            plan = self._plan = _Plan(self, sig)
        return plan

    @property
    def plan(self) -> "_Plan":
        """The recorded launches of a substep per thread (built on first use)."""
        return self._plan_now()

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

    def frame_metrics(self) -> dict:
        """The integrator's own figures for the last ``step()`` call (a frame), as
        metrics row entries: none for the explicit step."""
        return {}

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

    Built on the first substep and again whenever the model's arrays, dt, damping or
    gravity change (``Simulator._signature``). Recorded launches (``record_cmd``)
    skip the argument packing of ``wp.launch``: about 2-4 us each instead of 15-20.

    Threaded, the model's springs are cut by ``voxcol.parallel.spring_cuts`` (the
    split the implicit product uses too): thread 0 runs the serial terms (contacts,
    cell volume terms, walls, fills, observers) and the first springs, threads
    1..T-1 the rest into private rows; the integration sums them per vertex range.
    """

    def __init__(self, sim: Simulator, signature: tuple):
        self.signature = signature
        self.sim = sim
        m = sim.model
        T = sim.threads
        self.serial = T == 1
        self.collision_seconds = 0.0
        g = wp.vec3(*sim.gravity)
        decay, dt, n = sim._decay, sim.dt, m.num_vertices
        self.copies = [(m.forces, m.external_forces)]
        springs: list[list] = [[] for _ in range(T)]
        integrate: list[list] = [[] for _ in range(T)]
        if self.serial:
            self.spring_cuts = [0, m.num_springs]
            self.partials = None
        else:
            self.spring_cuts = spring_cuts(m.num_springs, T, self.thread0_load(sim))
            self.partials = wp.zeros((T - 1, n), dtype=wp.vec3, device=m.device)
        for t in range(T):
            lo, hi = self.spring_cuts[t], self.spring_cuts[t + 1]
            if hi > lo:
                out = m.forces if t == 0 else self.partials[t - 1]
                springs[t].append(sim.spring_term.launch_range(lo, hi, out, record=True))
        vcuts = [0, n] if self.serial or n < MIN_SPLIT_VERTICES else [lo for lo, _ in split_range(n, [1.0] * T)] + [n]
        for t in range(len(vcuts) - 1):
            lo, hi = vcuts[t], vcuts[t + 1]
            if hi <= lo:
                continue
            if self.partials is None:
                integrate[t].append(wp.launch(
                    integrate_kernels.integrate_semi_implicit_euler, dim=hi - lo,
                    inputs=[m.positions[lo:hi], m.velocities[lo:hi], m.forces[lo:hi], m.inv_masses[lo:hi],
                            g, decay, dt], device=m.device, record_cmd=True))
            else:
                integrate[t].append(wp.launch(
                    integrate_kernels.integrate_with_partials, dim=hi - lo,
                    inputs=[m.positions[lo:hi], m.velocities[lo:hi], m.forces[lo:hi], self.partials[:, lo:hi],
                            m.inv_masses[lo:hi], g, decay, dt], device=m.device, record_cmd=True))
        self.springs = springs
        self.integrate = integrate
        self.terms = sim.terms[1:]  # the springs are the launches above
        self.forces_jobs = [lambda t=t: self.forces_job(t) for t in range(T)]
        self.integrate_jobs = [lambda t=t: self.integrate_job(t) for t in range(T)]

    @staticmethod
    def thread0_load(sim: Simulator) -> float:
        """Thread 0's serial work in units of one spring evaluation (about 10 ns on one
        core): fixed numbers, never timings, so the split (and every sum) is the same
        in every run."""
        load = 0.0
        for col in sim.collisions:
            load += COLLISION_COST + COLLISION_COST_PER_SURFACE_VERTEX * (
                len(col.body_a.surface_vertices_np) + len(col.body_b.surface_vertices_np))
        load += CELL_COST_IN_SPRINGS * sim.model.num_cells
        load += FORCE_TERM_COST * (len(sim.force_terms) + len(sim.observers))
        return load + sim.model.num_vertices / 8.0  # the copy of the external loads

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
        for term in self.terms:
            term.add_forces()
        for observer in sim.observers:
            observer.sample()
        if timed:
            self.collision_seconds = _time.perf_counter() - c0
        if not self.serial:
            for launch in self.springs[0]:
                launch.launch()

    def integrate_job(self, t: int) -> None:
        for launch in self.integrate[t]:
            launch.launch()
