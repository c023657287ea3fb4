"""The quasi-static load step: Newton on the potential energy until it is settled.

Each iteration is an implicit step from rest (the mass M/h^2 beside K as a proximal
term) whose velocity change is the direction of a backtracking Armijo line search
on U - g^T M x (``voxcol.implicit.newton``), until the net force and the Newton
step are both small."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .. import _checks
from ..kernels import cg as cgk
from ..kernels.types import Eliminator
from .newton import ENERGY_NOISE


# Reusing a multigrid's levels between the Newton iterates of a load step: measured on
# implant_inflate, a rebuild cost about 2.9 s against 86 ms a CG iteration (loaded CPU),
# so a stale hierarchy paid while it cost fewer than ~30 extra iterations a direction.
# With the levels' fixed Galerkin maps a rebuild takes 0.15-0.17 s against 11.5 ms an
# iteration (~13 iterations), yet the tighter 1.2 and 3 measured worse over the whole
# run (196.5 s against 171.3 s, 4 load steps unsettled against 2); a direction that runs
# out of its stale budget now goes on from where it stopped (``_direction_with_staleness``).
STALE_GROWTH = 1.5  # a previous direction above 1.5x the fresh levels' CG iterations a decade ...
STALE_SLACK = 10.0  # ... plus 10 a decade rebuilds the levels for the next one
# The predictor's line search: alpha = 1 or 1/2, then it is dropped (an energy
# evaluation costs about a tenth of a Newton iterate).
PREDICTOR_HALVINGS = 1
# A contact vertex whose closest point lies on a shallow crease of the other surface
# (two faces at an angle theta, the bundled meshes' 1-2 degrees) meets a force that turns
# by theta within a sliver d theta wide (about 1 um at d = 0.1 mm): Newton's model, from
# either face, has no tangential curvature there, so the vertex steps over the sliver to
# the other face and back, its net force held at about f theta / 2 (measured on
# implant_inflate: 1.8e-4-6e-4 N on vertices carrying 0.02-0.03 N, for 14 of frame 17's
# 19 Newton iterations and 47 of frame 30's 52). After an iterate that leaves the
# largest net force above STAGNATION times the one before, each free vertex still above
# the tolerance whose force now points back along its last move, and forward at the
# move's start, is bisected along that move to where its force turns
# (``_settle_overshoots``).
STAGNATION = 0.5
OVERSHOOT_BISECTIONS = 6  # the move's 2^-6: 0.25 um of a 16 um overshoot, within the ~1 um sliver
# A stagnating iterate that the settle did not mend (no overshoot, or a settle refused)
# is taken for a slow mode (a vertex creeping along a flat contact, implant_inflate's
# frame 32: 0.06-0.2 mm a Newton step in one direction for 40 iterations): the projected
# Hessian is stiffer there than the energy, and the next line goes on doubling alpha
# past 1 while the slope at alpha is still above EXTEND_SLOPE of its start (a quadratic
# along the line then has its minimum beyond 2 alpha), within the step limit
# (``_extend_line``; each doubling judged against the last one kept, so rises within
# the rounding noise could add up over its at most log2(max_alpha) doublings, each
# still on a descending slope).
EXTEND_SLOPE = 0.5


def _decades(relative_residual: float) -> float:
    """Decades of residual reduction of a CG solve, at least half of one (a solve that
    stops at once carries no measure of the preconditioner)."""
    return max(0.5, -math.log10(max(relative_residual, 1e-30)))


class QuasiStatic:
    """Equilibrium solves of an ``ImplicitSimulator`` (a mixin: it uses the
    simulator's ``implicit_step``, the Newton pieces of ``voxcol.implicit.newton``,
    ``compute_forces``, ``operator`` and model)."""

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
                          time: float | None = None, step_tol: float | None = None) -> dict:
        """Quasi-static load step: Newton iterations with the Armijo line search on the
        potential energy until it is settled, ``max_steps`` iterations, or a stall (no
        trial of a line search lowered the energy: the state stays at the last
        accepted iterate). Settled: the largest net force on a free vertex is at most
        ``tol`` [N] and, where ``step_tol`` [m] is given, the last Newton step moved no
        free vertex farther than ``step_tol`` (a load step that meets the force test
        alone goes on iterating; with ``step_tol`` at least one direction is solved,
        so a load step that starts within ``tol`` measures its step too).

        The step is the whole direction's, h |dv| at alpha = 1 before the step cap
        (``full_step``): the quadratic model's distance to its minimum. The move
        accepted (alpha times the capped direction) is small also where the line
        search backtracked far from equilibrium (measured on implant_inflate: alpha =
        1/64 kept 12 um of a 770 um step at a 0.24 N residual). It is measured with the
        load step's proximal term M/h^2 in place: on implant_inflate's loaded load
        steps the step at h = 1, 10 and 100 s agreed within 0.2 % (6.28, 6.29, 6.29 um
        at frame 5), so at h = 1 s the mass hides none of the modes the pocket holds,
        while at its first load step (the expander not yet touching the pocket, free to
        slide and spin on the frictionless wall) the step grew as h^2 (0.063, 1.49,
        146 um): there the stiffness alone has no minimum, and a step without the
        proximal term could never pass.

        Predictor: a load step at a later time than the last two starts with the free
        vertices moved along the last load step's displacement, extrapolated linearly
        in time (``_predict``), where the Armijo line search on the energy at the new
        load accepts that move; the tests and the Newton iterations are the same from
        wherever it leaves the state.

        time: first move the drivers to this time [s] (the load step) and hold them;
        h: the implicit step [s] of the direction (default 1 s: M/h^2 small beside K,
        a proximal term that keeps a free-floating part solvable). Velocities are
        zero at the end. Returns {"steps", "iterations" (CG, summed), "residual_N",
        "residual_history_N", "step_m" (the last direction's step; nan where none was
        solved), "step_history_m", "converged" (both tests at the end), "cg_converged",
        "stalled", "line_search_trials", "accepted_by_slope", "stiffened_fill" (a stall
        at a slack fill's kink was retried with its stiff side, ``_stiffen_slack_fills``),
        "predicted" (the predictor's move was kept), "settled_overshoots" (iterates whose
        overshoots over a crease were bisected back, ``_settle_overshoots``),
        "extended_lines" (lines of a slow mode whose alpha went past 1, ``_extend_line``)}.
        """
        tol = _checks.positive("tol", tol)
        max_steps = _checks.positive_int("max_steps", max_steps)
        if step_tol is not None:
            step_tol = _checks.positive("step_tol", step_tol)
        h = 1.0 if h is None else _checks.positive("h", h)
        predictor = None
        if time is not None and time != self.time:
            predictor = self._predictor_scale(float(time))
            for drv in self.drivers:
                drv.apply(self.time, time)
            self.time = float(time)
        self._reset_frame()
        if self.operator.coarse_level is not None:
            self.operator.coarse_level.stale = True
        for b in self.bodies:  # from rest: the drivers' move leaves their velocities set
            b.velocities.zero_()
        exact = self.operator.exact_contact_hessian
        self.operator.exact_contact_hessian = True  # the load step's Newton: the contacts' exact, projected Hessian
        laws = [c.eliminator.law for c in self.collisions if c.eliminator.kind == Eliminator.SURFACE]
        blends = [law.crease_blend for law in laws]
        for law in laws:  # an energy smooth across creases, without which a vertex at rest on one stalls the step
            law.crease_blend = 1
        try:
            result = self._solve_equilibrium(tol, max_steps, h, step_tol, predictor)
            self._keep_load_step_end()
            return result
        finally:
            self.operator.exact_contact_hessian = exact
            for law, blend in zip(laws, blends):
                law.crease_blend = blend
            for term in self.terms:  # a stiffened slack fill (_stiffen_slack_fills) lasts one load step
                if getattr(term, "slack_stiffness", False):
                    term.slack_stiffness = False

    def _solve_equilibrium(self, tol: float, max_steps: int, h: float, step_tol: float | None,
                           predictor: float | None = None) -> dict:
        history, steps_m = [], []
        iterations = trials = by_slope = settled_overshoots = extended = 0
        creeping = False
        cg_ok, stalled, stiffened = True, False, False
        self._newton_buffers()
        self._nb["v0"].zero_()
        self._fresh_rate = self._last_rate = None  # CG iterations a decade: on just rebuilt levels, the last
        self.widen_surface_margins()
        res = self.newton_residual(h, 0.0, inertia=False)
        history.append(res)
        # The net force where the next line starts (``_settle_overshoots``), copied where it
        # is evaluated at the iterate: a line search that is refused (the predictor's, or one
        # retried with a stiffened fill) leaves "r" at the last trial whose slope it read.
        wp.copy(self._nb["r_start"], self._nb["r"])
        steps = 0
        phi = previous = None
        step = math.inf  # the last direction's full step [m]: none solved yet
        predicted = False

        def settled():
            return res <= tol and (step_tol is None or step <= step_tol)

        if not settled() and predictor is not None:
            phi, _ = self.potential()
            accepted, merit = self._predict(predictor, h, phi)
            if accepted:
                predicted, phi = True, merit
                res = self.newton_residual(h, 0.0, inertia=False)
                history.append(res)
                wp.copy(self._nb["r_start"], self._nb["r"])

        while not settled() and steps < max_steps:
            if phi is None:
                phi, _ = self.potential()
            self.save_iterate()
            self.pcg.tolerance = self.forcing(res, previous)
            try:
                it, cg_res, ok = self._direction_with_staleness(h)
            finally:
                self.pcg.tolerance = self.tolerance
            self._record(it, cg_res, ok)
            iterations += it
            cg_ok = cg_ok and ok
            steps += 1
            self.descent_direction(self.b)
            step = self.full_step(h)
            steps_m.append(step)
            kept_move = self.cap_step(h, step)
            pred = self._free_dot(self.b, self.dv)
            search = self.line_search(lambda alpha: self.potential(), phi, pred, h, move_velocity=False,
                                      slope=lambda: self.line_slope(h, 0.0, inertia=False))
            trials += search.trials
            by_slope += search.by_slope
            if not search.accepted:
                if self._stiffen_slack_fills():
                    stiffened = True
                    continue  # the same iterate again, with the fill's kink modelled from its stiff side
                stalled = True
                res = self.newton_residual(h, 0.0, inertia=False)
                history.append(res)
                break
            phi = search.merit
            if creeping and search.alpha == 1.0 and not search.by_slope:
                alpha, phi = self._extend_line(h, pred, phi, self.step_limit() / kept_move if kept_move > 0.0 else 1.0)
                extended += alpha > 1.0
            previous, res = res, self.newton_residual(h, 0.0, inertia=False)
            history.append(res)
            creeping = False
            if not settled() and res > STAGNATION * previous:
                kept, res, phi = self._settle_overshoots(h, tol, res, phi)
                if kept:
                    settled_overshoots += 1
                    history.append(res)
                creeping = not kept
            wp.copy(self._nb["r_start"], self._nb["r"])  # "r" is at the iterate left: the next line's start
        for b in self.bodies:
            b.velocities.zero_()
        self._sample_end_of_step()
        self.last_iterations = iterations
        return {"steps": steps, "iterations": iterations, "residual_N": res, "residual_history_N": history,
                "step_m": step if steps_m else math.nan, "step_history_m": steps_m,
                "converged": settled(), "cg_converged": cg_ok,
                "stalled": stalled, "line_search_trials": trials, "accepted_by_slope": by_slope,
                "stiffened_fill": stiffened, "predicted": predicted, "settled_overshoots": settled_overshoots,
                "extended_lines": extended}

    def _settle_overshoots(self, h: float, tol: float, res: float, phi: float) -> tuple[bool, float, float]:
        """After an accepted Newton iterate whose net force fell by less than
        ``STAGNATION``, where the vertex with the largest net force overshot (else
        nothing is done: a vertex creeping along a slow mode gains nothing from it,
        measured at implant_inflate's frame 32, which then spent 10 force evaluations
        an iterate for nothing): the free vertices whose net force is above ``tol``
        [N] and points back along their last move (f . dx < 0, dx from the line's
        start, saved by ``save_iterate``), where it pointed forward at the start
        (f0 . dx > 0), are moved back along dx together, each by bisection on the sign of its own f . dx
        (``OVERSHOOT_BISECTIONS`` force evaluations, contacts detected at each), to
        where that component turns: the minimum of the potential along its move, so
        each such move lowers it. Kept where the largest net force fell and the
        potential did not rise beyond its rounding noise (``ENERGY_NOISE``), else the
        iterate is restored. Returns (kept, the largest net force [N], the potential)
        at the state left. On CUDA the arrays are copied to the host: a few
        transfers of the positions, in stagnating load steps only."""
        nb, pos = self._nb, self.model.positions
        x_end = pos.numpy().copy()
        move = x_end - nb["x"].numpy()
        free = self.operator.mask.numpy() > 0.0
        force = nb["r"].numpy()  # h f at the iterate (``newton_residual``)
        along = np.einsum("ij,ij->i", force, move)
        along0 = np.einsum("ij,ij->i", nb["r_start"].numpy(), move)
        size = np.where(free, np.linalg.norm(force, axis=1), 0.0)
        reversed_ = free & (size > tol * h) & (along < 0.0) & (along0 > 0.0)
        if not reversed_[int(np.argmax(size))]:  # the largest net force is not an overshoot: a slow mode
            return False, res, phi
        picked = np.nonzero(reversed_)[0]
        start, dx = nb["x"].numpy()[picked], move[picked]  # indexing by an array copies
        lo, hi = np.zeros(picked.size), np.ones(picked.size)
        trial = x_end.copy()
        for _ in range(OVERSHOOT_BISECTIONS):
            mid = 0.5 * (lo + hi)
            trial[picked] = start + mid[:, None].astype(np.float32) * dx
            pos.assign(trial)
            self.newton_residual(h, 0.0, inertia=False)
            forward = np.einsum("ij,ij->i", nb["r"].numpy()[picked], dx) > 0.0
            lo, hi = np.where(forward, mid, lo), np.where(forward, hi, mid)
        trial[picked] = start + (0.5 * (lo + hi))[:, None].astype(np.float32) * dx
        pos.assign(trial)
        settled_res = self.newton_residual(h, 0.0, inertia=False)
        settled_phi, scale = self.potential()
        if settled_res < res and settled_phi <= phi + ENERGY_NOISE * scale:
            return True, settled_res, settled_phi
        pos.assign(x_end)
        return False, self.newton_residual(h, 0.0, inertia=False), phi

    def _extend_line(self, h: float, pred: float, phi: float, max_alpha: float) -> tuple[float, float]:
        """From alpha = 1 accepted on the line along ``dv`` (its start in the Newton
        buffers, ``pred`` = b . dv there): double alpha while the slope b(alpha) . dv is
        above ``EXTEND_SLOPE`` pred and 2 alpha is within ``max_alpha`` (the step limit
        over the move at alpha = 1), keeping the doubled point where the slope there is
        still positive (the potential descended all along the segment where it is
        convex on the line) and the potential is not above the last kept one beyond its
        rounding noise. Returns (alpha, the potential) at the point left."""
        alpha, best = 1.0, phi
        slope = self.line_slope(h, 0.0, inertia=False)
        while 2.0 * alpha <= max_alpha and slope > EXTEND_SLOPE * pred:
            self.place_on_line(2.0 * alpha, h)
            trial, scale = self.potential()
            trial_slope = self.line_slope(h, 0.0, inertia=False)
            if trial <= best + ENERGY_NOISE * scale and trial_slope > 0.0:
                alpha, best, slope = 2.0 * alpha, trial, trial_slope
                continue
            self.place_on_line(alpha, h)
            break
        return alpha, best

    def _direction_with_staleness(self, h: float) -> tuple[int, float, bool]:
        """The Newton direction (``implicit_step`` from rest, left in ``dv``), with a
        preconditioner whose levels would be rebuilt at every iterate
        (``rebuild_each_iterate``: the multigrid) reused while they still serve.
        CG's cost is measured as iterations per decade of residual reduction (the
        forcing tolerance changes from one direction to the next): the first
        iterate of a load step rebuilds; later ones keep the levels while the
        previous direction's rate was at most ``STALE_GROWTH`` times that of the
        last direction on fresh levels plus ``STALE_SLACK``, and a direction on
        stale levels gets twice that rate as its budget: past it, the levels are
        rebuilt and the direction solved again. Returns (CG iterations, summed;
        relative residual; converged)."""
        level = self.operator.coarse_level
        if not getattr(level, "rebuild_each_iterate", False):
            return self.implicit_step(h, quasi_static=True, integrate=False)
        fresh, allowed = self._fresh_rate, None
        if fresh is not None:
            allowed = STALE_GROWTH * fresh + STALE_SLACK
        if allowed is None or self._last_rate > allowed:
            level.stale = True
        rebuilds, cap = level.rebuilds, self.pcg.max_iterations
        if not level.stale:
            self.pcg.max_iterations = min(cap, max(1, math.ceil(2.0 * allowed * _decades(self.pcg.tolerance))))
        try:
            it, res, ok = self.implicit_step(h, quasi_static=True, integrate=False)
        finally:
            self.pcg.max_iterations = cap
        total = it
        decades = _decades(res)
        if level.rebuilds == rebuilds and not ok:  # stale levels ran out of their budget
            # Rebuilt at the same iterate (the operator's data is this direction's), and CG
            # goes on from the iterate it reached: restarted from zero, the stale part's
            # iterations were lost (18 % of load steps 5-6's CG iterations).
            cm, ck, cc = 1.0, h * h, h  # implicit_step's quasi-static coefficients
            level.stale = True
            level.update(cm, ck, cc)
            stale_res = res
            it, res, ok = self.pcg.solve(self.b, self.dv, cm, ck, cc, warm=True)
            wp.copy(self.dv_prev, self.dv)
            total += it
            decades = _decades(res / stale_res) if stale_res > 0.0 else _decades(res)  # the fresh levels' part
        self._last_rate = it / decades
        if level.rebuilds != rebuilds:
            self._fresh_rate = self._last_rate
        return total, res, ok

    def _predictor_scale(self, time: float) -> float | None:
        """For a load step at ``time`` [s]: the factor s of the predictor x + s (x_1 - x_2)
        (``_predict``), x_1 and x_2 the end states of the last two load steps (at t_1 =
        the clock, t_2 < t_1), s = (time - t_1) / (t_1 - t_2); None where there are
        not two, the load goes back, or the state is no longer the last one's end
        (bit for bit: a caller moved the bodies)."""
        kept = getattr(self, "_load_step_ends", None)
        if not kept or len(kept) < 2:
            return None
        (t2, x2), (t1, x1) = kept
        if not (t2 < t1 == self.time < time):
            return None
        if not (self.model.positions.numpy() == x1.numpy()).all():  # on CUDA a copy, once a load step
            return None
        return (time - t1) / (t1 - t2)

    def _keep_load_step_end(self):
        """The state a load step ended at, and its time, for the next load steps'
        predictor (the last two kept; a load step again at the same time replaces its
        own)."""
        kept = getattr(self, "_load_step_ends", None)
        if kept is None:
            kept = self._load_step_ends = []
        if kept and kept[-1][0] == self.time:
            wp.copy(kept[-1][1], self.model.positions)
            return
        if len(kept) == 2:
            _, spare = kept.pop(0)
        else:
            spare = wp.empty_like(self.model.positions)
        wp.copy(spare, self.model.positions)
        kept.append((self.time, spare))

    def _predict(self, scale: float, h: float, phi0: float) -> tuple[bool, float]:
        """The load step's first move: the free vertices along the last load step's
        displacement times ``scale`` (a linear extrapolation in time of the last two
        end states), capped to the step limit as a Newton step is and kept where the
        Armijo line search on the potential energy at the new load accepts it at
        alpha = 1 or 1/2 (contacts detected at every trial, as for a Newton step).
        The net force's vector at the current state must be in the Newton buffers
        ("r", ``newton_residual``). Returns (accepted, the potential there).

        Measured on implant_inflate (load steps 7, 14, 15, 18 from main's states): the
        1.25 mm step (capped from 1.41-1.46 mm) was accepted at alpha = 1 at each,
        the net force from 0.95-1.4 N to 0.11-0.24 N; 39 Newton and 626 CG iterations
        against 53 and 1091, the first Newton iterate's direction (1-2 CG iterations
        from a 1 N residual that the fill's step leaves) and the second's (34-67)
        saved."""
        (_, x2), (_, x1) = self._load_step_ends
        d, n, mask, nb = self.device, self.num_dofs, self.operator.mask, self._nb
        s = scale / h  # dv: a velocity over the step h, as a Newton direction is
        wp.launch(cgk.masked_axpby, dim=n, inputs=[x1, x1, mask, s, 0.0, self.dv], device=d)
        wp.launch(cgk.masked_axpby, dim=n, inputs=[x2, self.dv, mask, -s, 1.0, self.dv], device=d)
        move = self.full_step(h)
        if not move > 0.0:
            return False, phi0
        self.cap_step(h, move)
        pred = self._free_dot(nb["r"], self.dv)
        if not pred > 0.0:  # not downhill at the new load
            return False, phi0
        self.save_iterate()
        search = self.line_search(lambda alpha: self.potential(), phi0, pred, h, move_velocity=False,
                                  slope=lambda: self.line_slope(h, 0.0, inertia=False), halvings=PREDICTOR_HALVINGS)
        return search.accepted, search.merit

    def _stiffen_slack_fills(self) -> bool:
        """After a stalled line search: a slack fill's Jacobian (0) becomes its pushing
        side's K / V_t for the rest of the load step; True when one changed. A fill at
        or above its target has no curvature, but a step that shrinks the cavity below
        the target meets the full K / V_t at once: measured on implant_inflate's first
        load step, the fill's energy rose by 6.9e-3 J at alpha = 1 along a direction
        that predicted a 2.5e-6 J fall, and every halving still rose (a stall at
        1.2e-3 N)."""
        changed = False
        for term in self.terms:
            if getattr(term, "slack_stiffness", None) is False:
                term.slack_stiffness = changed = True
        return changed

