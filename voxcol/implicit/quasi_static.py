"""The quasi-static load step: implicit steps from rest until the net force vanishes."""

from __future__ import annotations

import math

import warp as wp

from .. import _checks
from ..kernels import cg as cgk

MAX_BACKTRACKS = 4  # halvings of a step whose net force grew ...
BACKTRACK_GROWTH = 2.0  # ... by more than this factor (Newton on contacts is not monotone)


class QuasiStatic:
    """Equilibrium solves of an ``ImplicitSimulator`` (a mixin: it uses the
    simulator's ``implicit_step``, ``compute_forces``, ``operator`` and model)."""

    def _retake_step(self, before, h: float, factor: float):
        """Back to the positions ``before`` the step, then the step's dv times ``factor``."""
        d, n = self.device, self.num_dofs
        m = self.model
        for b, x0 in zip(self.bodies, before):
            wp.copy(b.positions, x0)
        m.velocities.zero_()
        self.operator.update_mask()
        wp.launch(cgk.scale_vectors, dim=n, inputs=[self.dv, factor], device=d)
        wp.launch(cgk.integrate, dim=n, inputs=[m.positions, m.velocities, self.dv, self.mask, h], device=d)
        m.velocities.zero_()

    def quasi_static_step_limit(self) -> float:
        """Largest vertex move [m] of one quasi-static step: half the smallest contact
        radius (a vertex that moves farther in one linear step can pass its partner
        before the next detection), else half the smallest lattice spacing."""
        lengths = [c.radius for c in self.collisions] or [float(b.spacing) for b in self.bodies]
        return 0.5 * min(lengths)

    def _limit_step(self, h: float):
        """Scale the free vertices' dv so that no vertex moves more than the step limit:
        a Newton step on the elastic energy may overshoot far where the contact set
        changes (one read of a device scalar)."""
        d, n = self.device, self.num_dofs
        self._norms.zero_()
        wp.launch(cgk.max_free_length, dim=n, inputs=[self.dv, self.mask, self._norms], device=d)
        move = h * float(self._norms.numpy()[0])
        limit = self.quasi_static_step_limit()
        if move > limit:
            wp.launch(cgk.scale_vectors, dim=n, inputs=[self.dv, limit / move], device=d)

    # -- quasi-static -------------------------------------------------------------------
    def residual_force(self) -> tuple[float, float]:
        """(max, 2-norm) of the net force [N] (gravity included) on the free vertices
        at the current state."""
        self.compute_forces()
        self._norms.zero_()
        wp.launch(cgk.free_force_norms, dim=self.num_dofs, device=self.device,
                  inputs=[self.model.forces, self.model.masses, wp.vec3(*self.gravity), self.mask, self._norms])
        m, s = self._norms.numpy()
        return float(m), math.sqrt(float(s))

    def solve_equilibrium(self, tol: float = 1.0e-4, max_steps: int = 50, *, h: float | None = None,
                          time: float | None = None) -> dict:
        """Quasi-static load step: implicit steps of size h from rest until the largest
        net force on a free vertex is below ``tol`` [N] (or ``max_steps``).

        time: first move the drivers to this time [s] (the load step) and hold them;
        h: step [s] (default 1 s: with M/h^2 small each step is a Newton step on the
        elastic energy, regularised by the mass). Velocities are zero at the end.
        Returns {"steps", "iterations", "residual_N", "residual_history_N",
        "converged", "cg_converged"}.
        """
        tol = _checks.positive("tol", tol)
        max_steps = _checks.positive_int("max_steps", max_steps)
        h = 1.0 if h is None else _checks.positive("h", h)
        if time is not None and time != self.time:
            for drv in self.drivers:
                drv.apply(self.time, time)
            self.time = float(time)
        self._reset_frame()
        if self.operator.coarse_level is not None:
            self.operator.coarse_level.stale = True
        for b in self.bodies:  # from rest: the drivers' move leaves their velocities set
            b.velocities.zero_()
        history = []
        iterations = 0
        cg_ok = True
        res, norm = self.residual_force()
        history.append(res)
        steps = 0
        before = [wp.empty_like(b.positions) for b in self.bodies]
        while res > tol and steps < max_steps:
            for b, x0 in zip(self.bodies, before):
                wp.copy(x0, b.positions)
            it, cg_res, ok = self.implicit_step(h, quasi_static=True)
            self._record(it, cg_res, ok)
            iterations += it
            cg_ok = cg_ok and ok
            steps += 1
            for b in self.bodies:
                b.velocities.zero_()
            new_res, new_norm = self.residual_force()
            # Backtracking: where the contact set or the fill's push switches within a
            # step, the linear step can overshoot; halve it while the net force grows.
            for _ in range(MAX_BACKTRACKS):
                if new_norm <= BACKTRACK_GROWTH * norm:
                    break
                self._retake_step(before, h, 0.5)
                new_res, new_norm = self.residual_force()
            res, norm = new_res, new_norm
            history.append(res)
        for b in self.bodies:
            b.velocities.zero_()
        self._sample_end_of_step()
        self.last_iterations = iterations
        return {"steps": steps, "iterations": iterations, "residual_N": res, "residual_history_N": history,
                "converged": res <= tol, "cg_converged": cg_ok}

