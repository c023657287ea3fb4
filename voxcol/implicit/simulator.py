"""ImplicitSimulator: the linearly implicit backward-Euler step over a model's terms."""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import warp as wp

from .. import _checks
from ..body import Body
from ..kernels import cg as cgk
from ..simulator import Simulator
from .coarse import TwoLevel
from .multigrid import Multigrid
from .operator import Operator
from .pcg import PCG
from .newton import Newton
from .quasi_static import QuasiStatic

log = logging.getLogger("voxcol.implicit")

PRECONDITIONERS = ("two_level", "jacobi", "multigrid")


class ImplicitSimulator(QuasiStatic, Newton, Simulator):
    """Simulator with the linearly implicit backward-Euler step.

    Same arguments as ``Simulator`` (the explicit stability check is skipped: the
    point is a dt above it; ``stability_limit()`` still reports the explicit bound),
    plus:

    tolerance: relative residual |r| / |b| at which CG stops (b the filtered
        right-hand side); max_iterations: CG iteration cap per step;
    atol: absolute floor on |r| [N*s] (a momentum): a body at rest has a right-hand
        side near float32's underflow, where no relative residual can be reached;
    check_every: iterations between host reads of the residual (default 1 on the
        CPU, where a read costs nothing, 8 on CUDA);
    psd: clamp the indefinite parts of the Jacobian (compressed springs' and line
        contacts' geometric terms, the cell volume terms' K (V/V0 - 1) d2V/dx2) so
        the matrix is SPD (False: the exact Jacobian, for tests; CG may then fail);
    warm_start: start CG from the previous step's dv;
    solver: "pcg" (``voxcol.implicit.pcg``: on-device scalars, recorded launches) or
        "warp" (``warp.optim.linear.cg`` with the same operator and preconditioner);
    threads: CPU threads for the CG product (None or 0: all cores; 1 on CUDA).
        Results are bit-identical for a given thread count;
    coarse: edge of the aggregates of the two-level preconditioner
        (``voxcol.implicit.coarse.TwoLevel``), in lattice spacings of each body (0:
        block Jacobi alone), grown by half until at most ``max_coarse_unknowns``;
    coarse_refresh: ``step()`` calls (frames, in the runner) between rebuilds of the
        coarse matrix (the multigrid's matrices too);
    preconditioner: "two_level" (block Jacobi plus the aggregates' coarse solve,
        ``coarse`` 0 leaves the Jacobi alone), "jacobi", or "multigrid" (the V-cycle
        of ``voxcol.implicit.multigrid.Multigrid``, coarsest level at most
        ``multigrid_coarse_unknowns``, ``multigrid_sweeps`` smoothing sweeps each way);
    newton_iterations: Newton iterations per time step at most (1: the linearly
        implicit step; more: ``voxcol.implicit.newton``, the incremental potential
        minimised with the Armijo line search, every iteration's direction from PCG);
    newton_tolerance: the largest net force [N] of the step's equation on a free
        vertex at which the Newton iterations of a time step stop.

    ``operator`` (``voxcol.implicit.Operator``), ``pcg`` (``PCG``) and
    ``operator.coarse_level`` are the pieces. After each step: ``last_iterations``,
    ``last_residual`` (relative), ``converged``; per ``step()`` call (a frame):
    ``max_iterations_in_frame``, ``iterations_in_frame``, ``max_residual_in_frame``,
    ``failures_in_frame``, ``converged_in_frame``; over the run: ``total_iterations``,
    ``total_failures``. A step whose CG did not converge is still taken (with the
    iterate reached) and logged once per ``step()`` call as a warning.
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
        tolerance: float = 1.0e-3,
        max_iterations: int = 200,
        atol: float = 1.0e-15,
        check_every: int | None = None,
        psd: bool = True,
        warm_start: bool = True,
        solver: str = "pcg",
        threads: int | None = None,
        coarse: float = 4.0,
        coarse_refresh: int = 8,
        max_coarse_unknowns: int = 1500,
        newton_iterations: int = 1,
        newton_tolerance: float = 1.0e-3,
        preconditioner: str = "two_level",
        multigrid_coarse_unknowns: int = 600,
        multigrid_sweeps: int = 1,
        observers: Sequence = (),
    ):
        super().__init__(bodies, collisions, drivers, force_terms, dt=dt, gravity=gravity, damping=damping,
                         check_stability=False, threads=threads, observers=observers)
        try:
            self.tolerance = _checks.positive("tolerance", tolerance)
            self.atol = _checks.non_negative("atol", atol)
            self.max_iterations = _checks.positive_int("max_iterations", max_iterations)
            self.coarse = _checks.non_negative("coarse", coarse)
            self.coarse_refresh = _checks.positive_int("coarse_refresh", coarse_refresh)
            self.max_coarse_unknowns = _checks.positive_int("max_coarse_unknowns", max_coarse_unknowns)
            self.warm_start = bool(warm_start)
            self.newton_iterations = _checks.positive_int("newton_iterations", newton_iterations)
            self.newton_tolerance = _checks.positive("newton_tolerance", newton_tolerance)
            self.device = d = self.model.device
            if check_every is None:
                check_every = 1 if d.is_cpu else 8
            self.check_every = _checks.positive_int("check_every", check_every)
            self.operator = op = Operator(self.model, self.terms, threads=self.threads, psd=psd)
            self.preconditioner = _checks.choice("preconditioner", preconditioner, PRECONDITIONERS)
            if self.preconditioner == "multigrid":
                if solver != "pcg":
                    raise ValueError(f"preconditioner 'multigrid' needs solver 'pcg', got {solver!r}")
                op.coarse_level = Multigrid(op, _checks.positive_int("multigrid_coarse_unknowns",
                                                                     multigrid_coarse_unknowns),
                                            self.coarse_refresh, _checks.positive_int("multigrid_sweeps",
                                                                                      multigrid_sweeps))
            elif self.preconditioner == "two_level" and self.coarse:
                op.coarse_level = TwoLevel(op, self.coarse, self.max_coarse_unknowns, self.coarse_refresh)
            if d.is_cpu and self.threads > 1:  # called from this thread: detections and spring energies split
                for col in self.collisions:
                    if hasattr(col.eliminator, "query_pool"):
                        col.eliminator.query_pool = op.worker_pool
                self.spring_term.energy_pool = op.worker_pool
            self.pcg = PCG(op, tolerance=self.tolerance, atol=self.atol, max_iterations=self.max_iterations,
                           check_every=self.check_every, solver=solver)
            self.num_dofs = n = op.num_dofs
            f3 = lambda: wp.zeros(n, dtype=wp.vec3, device=d)  # noqa: E731
            self.b, self.dv, self.dv_prev = f3(), f3(), f3()  # right-hand side, velocity change, its last value
            self._norms = wp.zeros(2, dtype=float, device=d)
            self.last_iterations, self.last_residual, self.converged = 0, 0.0, True
            self.total_iterations = self.total_failures = self.steps_done = 0
            self._reset_frame()
        except BaseException:
            if self._joined_here:
                self.model.detach()
            raise

    # -- views of the pieces ----------------------------------------------------------
    @property
    def mask(self):
        return self.operator.mask

    @property
    def pdiag(self):
        return self.operator.pdiag

    @property
    def pinv(self):
        return self.operator.pinv

    @property
    def psd(self) -> bool:
        return self.operator.psd

    @property
    def num_slots(self) -> int:
        return self.operator.num_slots

    # -- forces --------------------------------------------------------------------------
    def compute_forces(self, with_springs: bool = True):
        """Forces [N] at the current state into every body's ``forces`` (springs,
        contacts, walls, fill pressure; no gravity, no global damping), as the
        explicit step computes them. The step itself passes with_springs=False: its
        spring pass (``assemble``) adds the spring forces in the same pass."""
        for body in self.bodies:
            wp.copy(body.forces, body.external_forces)
        if with_springs:
            self.spring_term.add_forces()
        for term in self.terms[1:]:
            term.add_forces(measure=False)  # a wall's metric is sampled at the end of the step
        self.operator.update_mask()

    def _sample_end_of_step(self):
        """Contacts at the end state, then the observers and the terms that measure
        (walls): the force backward Euler applied over the step is the end-of-step
        force, so a frame's mean of these is the applied mean, and the collisions'
        contacts and contact forces read after a frame are those of its end state.
        One more detection per step, a small part of a CG solve."""
        measured = [term for term in self.force_terms if term.measures]
        if not self.observers and not measured:
            return
        for col in self.collisions:
            col.add_forces()
        for observer in self.observers:
            observer.sample()
        for term in measured:
            term.add_forces(measure=True)

    def assemble(self, cm: float, ck: float, cc: float, spring_forces: bool = True):
        """Jacobian data at the current state and the preconditioner (``Operator``);
        with ``spring_forces`` the spring forces are added into the model's forces."""
        self.operator.assemble(cm, ck, cc, forces=self.model.forces if spring_forces else None)

    def product(self, p: wp.array, y: wp.array, cm: float, ck: float, cc: float):
        """y = cm M p + ck K p + cc C p (unfiltered), from the assembled data."""
        self.operator.product(p, y, cm, ck, cc)

    def jacobian_products(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(df/dx p, df/dv p) [N/m * m, N*s/m * m/s] at the current state, for a
        (num_dofs, 3) direction p in the global numbering (bodies in order), with the
        integrator's Jacobian (clamped when ``psd``). Global damping is left out."""
        self.compute_forces()
        self.assemble(1.0, 1.0, 1.0, spring_forces=False)
        pw = wp.array(np.asarray(p, dtype=np.float32), dtype=wp.vec3, device=self.device)
        y = wp.zeros_like(pw)
        self.product(pw, y, 0.0, 1.0, 0.0)
        kx = -y.numpy().astype(np.float64)
        self.product(pw, y, 0.0, 0.0, 1.0)
        cv = -y.numpy().astype(np.float64)
        return kx, cv

    def global_forces(self) -> np.ndarray:
        """All forces [N] at the current state (no gravity), global numbering."""
        self.compute_forces()
        return self.model.forces.numpy().astype(np.float64)

    # -- the step ------------------------------------------------------------------------
    def implicit_step(self, h: float, *, t0: float | None = None, t1: float | None = None,
                      quasi_static: bool = False, integrate: bool = True) -> tuple[int, float, bool]:
        """One linearly implicit step of size h [s] from the current state (no driver
        update, no clock). quasi_static: start from v = 0 and skip global damping;
        integrate: False leaves the state as it was and the solution in ``dv`` (the
        Newton direction of a load step)."""
        d, n, op, m = self.device, self.num_dofs, self.operator, self.model
        if quasi_static:
            m.velocities.zero_()
        self.compute_forces(with_springs=False)
        beta = 0.0 if quasi_static else self.damping
        cm, ck, cc = 1.0 + h * beta, h * h, h
        self.assemble(cm, ck, cc)  # adds the spring forces into f
        ws = self.pcg.ws  # K v0 for the right-hand side, in the CG's product vector
        if quasi_static:  # from rest: K 0 is zero (up to the sign of a zero), not formed
            ws.ap.zero_()
        else:
            self.product(m.velocities, ws.ap, 0.0, 1.0, 0.0)
        wp.launch(cgk.rhs, dim=n, device=d,
                  inputs=[m.forces, m.masses, m.velocities, ws.ap, m.velocities, wp.vec3(*self.gravity), beta, 0.0, h,
                          self.b])
        # Start values: prescribed dv on constrained vertices, previous dv on free ones.
        if self.warm_start and not quasi_static:
            wp.copy(self.dv, self.dv_prev)
            wp.launch(cgk.mask_vector, dim=n, inputs=[self.dv, op.mask, 1], device=d)
        else:
            self.dv.zero_()
        warm = self.warm_start and not quasi_static
        prescribed = t0 is not None and t1 is not None and t1 > t0
        if prescribed:
            for drv in self.drivers:
                drv.prescribe(self.dv, t0, t1)
        it, res, ok = self.pcg.solve(self.b, self.dv, cm, ck, cc, warm=warm, zero_start=not warm and not prescribed)
        wp.copy(self.dv_prev, self.dv)
        if integrate:
            wp.launch(cgk.integrate, dim=n, inputs=[m.positions, m.velocities, self.dv, op.mask, h], device=d)
        return it, res, ok

    def _record(self, it: int, res: float, ok: bool):
        self.last_iterations, self.last_residual, self.converged = it, res, ok
        self.total_iterations += it
        self.steps_done += 1
        self.iterations_in_frame += it
        self.steps_in_frame += 1
        self.max_iterations_in_frame = max(self.max_iterations_in_frame, it)
        self.max_residual_in_frame = max(self.max_residual_in_frame, res)
        if not ok:
            self.total_failures += 1
            self.failures_in_frame += 1
            self.converged_in_frame = False

    def newton_step(self, h: float, t0: float, t1: float):
        """One time step by Newton iterations on the incremental potential
        (``voxcol.implicit.newton``): the first is the linearly implicit step from x0,
        line-searched along x0 + alpha h v1 with the drivers already at the step's
        end; each further one from the iterate, until the net force of the step's
        equation is below ``newton_tolerance`` or a line search stalls."""
        nb = self._newton_buffers()
        m, d, n, mask = self.model, self.device, self.num_dofs, self.operator.mask
        beta = self.damping
        cm, ck, cc = 1.0 + h * beta, h * h, h
        wp.copy(nb["x0"], m.positions)
        wp.copy(nb["v0"], m.velocities)
        self.pcg.tolerance = self.forcing(0.0, None)
        try:
            it, cg_res, ok = self.implicit_step(h, t0=t0, t1=t1, integrate=False)
        finally:
            self.pcg.tolerance = self.tolerance
        self._record(it, cg_res, ok)
        res = None  # the step equation's net force [N] at the iterate
        # The first line: from x0 at rest velocity along v1 = v0 + dv (free vertices).
        wp.launch(cgk.mask_vector, dim=n, inputs=[self.dv, mask, 1], device=d)
        wp.launch(cgk.add_masked, dim=n, inputs=[self.dv, nb["v0"], mask], device=d)
        for drv in self.drivers:
            drv.apply(t0, t1)
        wp.launch(cgk.mask_vector, dim=n, inputs=[m.velocities, mask, 0], device=d)
        self.product(self.dv, nb["r"], cm, ck, cc)
        pred = self._free_dot(self.dv, nb["r"])
        newton, stalls = 1, 0
        b = None
        # The conservative merit at the iterate: a line's start is the point the last
        # line search accepted, where its trial already evaluated it (the same
        # positions, the same contacts): kept rather than evaluated again, one
        # potential (every term's energy, a contact detection) less an iteration.
        phi_here = None
        while True:
            move = self.cap_step(h)
            if b is not None:
                pred = self._free_dot(b, self.dv)
            self.product(self.dv, nb["cdv"], 0.0, 0.0, 1.0)  # the damping's quadratic along the line
            a1, a2 = self._free_dot(m.velocities, nb["cdv"]), self._free_dot(self.dv, nb["cdv"])
            phi0 = phi_here if phi_here is not None else self._conservative_merit(h, beta)[0]
            self.save_iterate()
            trial = {}

            def merit(alpha):
                phi, scale = self._conservative_merit(h, beta)
                trial["phi"] = phi
                return phi + h * (alpha * a1 + 0.5 * alpha * alpha * a2), scale

            search = self.line_search(merit, phi0, pred, h, move_velocity=True,
                                      slope=lambda: self.line_slope(h, beta, inertia=True))
            if not search.accepted:
                stalls += 1
                break
            phi_here = trial["phi"]
            previous, res = res, self.newton_residual(h, beta, inertia=True)  # b in nb["r"]
            if res <= self.newton_tolerance or newton >= self.newton_iterations or search.alpha * move <= 1e-12:
                break
            self.assemble(cm, ck, cc, spring_forces=False)
            b = nb["r"]
            self.dv.zero_()
            self.pcg.tolerance = self.forcing(res, previous)
            try:
                it, cg_res, ok = self.pcg.solve(b, self.dv, cm, ck, cc, warm=False)
            finally:
                self.pcg.tolerance = self.tolerance
            self._record(it, cg_res, ok)
            self.descent_direction(b)
            newton += 1
        self.newton_in_frame += newton
        self.newton_max_in_frame = max(self.newton_max_in_frame, newton)
        self.stalls_in_frame += stalls

    def _conservative_merit(self, h: float, beta: float) -> tuple[float, float]:
        """(U - g^T M x + inertia, scale) [J] at the current positions."""
        u, scale = self.potential()
        inertia = self.inertia_potential(h, beta)
        return u + inertia, scale + abs(inertia)

    def _reset_frame(self):
        self.newton_in_frame = self.newton_max_in_frame = self.stalls_in_frame = 0
        self.steps_in_frame = 0
        self.iterations_in_frame = 0
        self.max_iterations_in_frame = 0
        self.max_residual_in_frame = 0.0
        self.failures_in_frame = 0
        self.converged_in_frame = True

    def frame_metrics(self) -> dict:
        """The frame's CG solves: iterations (largest, mean), worst residual, converged."""
        row = {"cg_iterations_max": self.max_iterations_in_frame,
               "cg_iterations_mean": self.iterations_in_frame / max(1, self.steps_in_frame),
               "cg_residual_max": self.max_residual_in_frame, "cg_converged": bool(self.converged_in_frame)}
        if self.newton_iterations > 1:
            row.update({"newton_iterations_max": self.newton_max_in_frame, "line_search_stalls": self.stalls_in_frame})
        return row

    def substep(self):
        """One implicit time step dt, then the drivers (as the explicit step)."""
        t0 = self.time
        t1 = (self.substeps_done + 1) * self.dt
        if self.newton_iterations > 1:
            self.newton_step(self.dt, t0, t1)
        else:
            it, res, ok = self.implicit_step(self.dt, t0=t0, t1=t1)
            self._record(it, res, ok)
        self.substeps_done += 1
        self.time = self.substeps_done * self.dt
        for drv in self.drivers:
            drv.apply(t0, self.time)
        self._sample_end_of_step()

    def step(self, substeps: int = 1):
        """Advance ``substeps`` time steps; the frame counters restart here, and the
        coarse matrix is rebuilt at the first of them every ``coarse_refresh`` calls
        (between rebuilds it is a fixed SPD matrix: a valid preconditioner, if a
        staler one)."""
        self._reset_frame()
        if self.operator.coarse_level is not None:
            self.operator.coarse_level.start_frame()
        super().step(substeps)
        if self.failures_in_frame:
            log.warning("implicit step: CG did not reach relative residual %.3g in %d of %d steps "
                        "(worst %.3g, cap %d iterations); raise max_iterations or lower dt",
                        self.tolerance, self.failures_in_frame, substeps, self.max_residual_in_frame,
                        self.max_iterations)

    def close(self) -> None:
        """Stop the worker threads (they also stop when the simulator is dropped)."""
        self.operator.close()
        super().close()
