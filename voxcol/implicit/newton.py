"""Newton iterations on the incremental potential, with a backtracking Armijo line search.

Backward Euler's end-of-step positions x = x0 + h v minimise (Kane et al. 2000;
Gast et al. 2015, "Optimization integrator")

    Phi(x) = (1 + h beta) / (2 h^2) |x - x0|_M^2 - (1/h) v0^T M (x - x0)
             + U(x) - g^T M x + D(x),

U every term's potential energy (``ForceTerm.energy``: springs, cells, contacts,
walls, fill), beta the global damping and D the viscous terms' dissipation, held as
the quadratic (1/(2h)) (x - x0)^T C (x - x0) of the damping matrix C assembled at the
iterate (Kelvin-Voigt springs, contact and wall damping: C is their exact
-df/dv, so dD/dx at the iterate is minus their force). A quasi-static load step
minimises U - g^T M x alone.

One iteration: forces and PSD-projected Jacobian blocks at the iterate (the
operator's ``psd``), b = -h grad Phi on the free vertices, (M (1 + h beta) + h C +
h^2 K) dv = b by PCG to a relative residual that tightens as the iterations
converge (``forcing``; for a load step the mass stays as a proximal term, M/h^2
beside K with h = 1 s), the step capped so that no vertex moves more than the step
limit (half the smallest contact radius, or half the surface rule's detection
margin: a vertex cannot pass a contact between two detections), then the line search:
alpha = 1, 1/2, 1/4, ... until

    Phi(x + alpha h dv) <= Phi(x) - c alpha b . dv     (Armijo, c = 1e-4).

Every evaluation of Phi evaluates every term's energy at the trial positions, and
the contact terms detect their contacts there anew: a contact that a trial move
creates is in the energy that judges it. Where CG's direction is not a descent
direction (b . dv <= 0: a failed solve), block Jacobi's P^-1 b is taken instead.

Float32 rounding: Phi is a float64 sum of float32 element energies of float32
positions, so it carries a rounding noise of up to about 1e-3 of the summed
magnitudes (``ENERGY_NOISE``); close to equilibrium the decrease of a Newton step
is far below it. A trial whose change of
Phi is within that noise is judged by the slope instead, which the forces give
without cancellation: it is accepted only while Phi still descends there
(b(alpha) . dv > 0, so Phi fell all along the segment where it is convex along
the line). Outside the noise, never an increase. When no trial is accepted the
iterate stays where it was and the solve reports a stall.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import cg as cgk

ARMIJO = 1.0e-4  # sufficient decrease c
FORCING_MAX = 0.1  # loosest relative CG residual of a Newton direction (Eisenstat & Walker 1996)
MAX_HALVINGS = 10  # alpha down to 1/1024
# Rounding noise of Phi relative to its summed magnitudes: measured 6e-4 on
# implant_inflate near equilibrium (Phi 3.5e-6 J jumping by 0.7-3e-9 J between trials
# 1e-6 of a spacing apart: the float32 positions' rounding times the springs' tensions,
# which do not cancel in the energy as they do in the net force).
ENERGY_NOISE = 1.0e-3


class LineSearchResult:
    """One line search: ``accepted``, ``alpha``, ``merit`` (Phi at the point kept),
    ``trials`` (evaluations of Phi), ``by_slope`` (accepted within the noise on a
    still descending slope)."""

    __slots__ = ("accepted", "alpha", "merit", "trials", "by_slope")

    def __init__(self, accepted, alpha, merit, trials, by_slope):
        self.accepted, self.alpha, self.merit, self.trials, self.by_slope = accepted, alpha, merit, trials, by_slope


class Newton:
    """The pieces of the energy-based solve (a mixin of ``ImplicitSimulator``: it uses
    the simulator's model, operator, PCG, ``compute_forces`` and terms)."""

    def _newton_buffers(self):
        if getattr(self, "_nb", None) is None:
            d, n = self.device, self.num_dofs
            f3 = lambda: wp.zeros(n, dtype=wp.vec3, device=d)  # noqa: E731
            # iterate x, v at the line's start; the step's x0, v0; a residual and the one at the
            # line's start (``QuasiStatic._settle_overshoots``); C dv
            self._nb = {"x": f3(), "v": f3(), "x0": f3(), "v0": f3(), "r": f3(), "r_start": f3(), "cdv": f3(),
                        "zero": f3(), "dots": wp.zeros(4, dtype=float, device=d)}
        return self._nb

    # -- the potential -----------------------------------------------------------------
    def potential(self) -> tuple[float, float]:
        """(U - g^T M x, sum of the magnitudes of its parts) [J] at the current
        positions: every term's energy (contacts detected anew) plus gravity's."""
        m = self.model
        x = m.positions.numpy().astype(np.float64)
        parts = [-float(np.dot(m.masses.numpy().astype(np.float64) @ x, np.asarray(self.gravity)))]
        parts += [term.energy() for term in self.terms]
        return float(sum(parts)), float(sum(abs(p) for p in parts))

    def inertia_potential(self, h: float, beta: float) -> float:
        """(1 + h beta)/(2 h^2) |x - x0|_M^2 - (1/h) v0^T M (x - x0) [J] over the free
        vertices, x0 and v0 the step's start (``_newton_buffers``)."""
        nb = self._nb
        out = nb.get("inertia")
        if out is None:
            out = nb["inertia"] = wp.zeros(self.num_dofs, dtype=wp.float64, device=self.device)
        # One kernel pass and a float64 sum: the host's float64 copies and masked
        # gathers of four arrays took 30 ms a call on cylinder_press (loaded CPU),
        # two calls a Newton iteration.
        wp.launch(cgk.inertia_energies, dim=self.num_dofs, device=self.device,
                  inputs=[self.model.positions, nb["x0"], nb["v0"], self.model.masses, self.operator.mask,
                          wp.float64((1.0 + h * beta) / (2.0 * h * h)), wp.float64(1.0 / h)], outputs=[out])
        return float(np.sum(out.numpy()))

    def _free_dot(self, a, b) -> float:
        dots = self._nb["dots"]
        dots.zero_()
        wp.launch(cgk.free_dot, dim=self.num_dofs, inputs=[a, b, self.operator.mask, dots, 0], device=self.device)
        return float(dots.numpy()[0])

    def _max_free(self, a) -> float:
        self._norms.zero_()
        wp.launch(cgk.max_free_length, dim=self.num_dofs, inputs=[a, self.operator.mask, self._norms],
                  device=self.device)
        return float(self._norms.numpy()[0])

    def newton_residual(self, h: float, beta: float, inertia: bool) -> float:
        """Largest |b| / h [N] over free vertices at the current state: the net force
        of the step's equation (a load step's: the net force with gravity)."""
        nb = self._newton_buffers()
        self.compute_forces()
        m = self.model
        wp.launch(cgk.rhs, dim=self.num_dofs, device=self.device,
                  inputs=[m.forces, m.masses, m.velocities, nb["zero"], nb["v0"], wp.vec3(*self.gravity), beta,
                          1.0 if inertia else 0.0, h, nb["r"]])
        return self._max_free(nb["r"]) / h

    def line_slope(self, h: float, beta: float, inertia: bool) -> float:
        """b . dv over free vertices at the current state (b in the "r" buffer): > 0
        while the potential still descends along dv."""
        self.newton_residual(h, beta, inertia)
        return self._free_dot(self._nb["r"], self.dv)

    def step_limit(self) -> float:
        """Largest vertex move [m] of one Newton step: half the smallest contact radius
        of a vertex rule, half the detection margin of a surface rule (a vertex that
        moves farther could pass its partner unseen; the two bodies' moves together
        stay within the margin, so the rule never has to grow it), else half the
        smallest lattice spacing."""
        lengths = []
        for c in self.collisions:
            margin = getattr(c.eliminator, "margin", None)
            lengths.append(0.5 * float(margin if margin else c.radius))
        return min(lengths) if lengths else 0.5 * min(float(b.spacing) for b in self.bodies)

    def widen_surface_margins(self):
        """A load step's Newton steps move vertices millimetres, the surface rule's
        default margin (its thickness) would cap them at a tenth of a millimetre:
        widen each surface rule's margin (never narrow it) to half the pair's radius,
        as far as the grid still covers the search band plus B's triangles
        (``face_size.check_surface_radius``: at 90 % of that room)."""
        from ..collision.face_size import triangle_reach

        for c in self.collisions:
            el = c.eliminator
            if getattr(el, "margin", None) is None:
                continue
            room = 0.9 * (c.radius - triangle_reach(c.body_b)) - el.thickness
            wanted = min(0.5 * c.radius, room)
            if wanted > el.margin:
                el.margin = wanted

    def full_step(self, h: float) -> float:
        """Largest move [m] of a free vertex along the whole direction, h |dv| (alpha = 1,
        before ``cap_step``): the quadratic model's distance to its minimum."""
        return h * self._max_free(self.dv)

    def cap_step(self, h: float, move: float | None = None) -> float:
        """Scale the free part of ``dv`` so that no vertex moves more than the step
        limit; returns the largest move [m] kept. move: ``full_step(h)`` where the
        caller has it already (one host read less)."""
        if move is None:
            move = self.full_step(h)
        limit = self.step_limit()
        if move > limit:
            wp.launch(cgk.scale_vectors, dim=self.num_dofs, inputs=[self.dv, limit / move], device=self.device)
            return limit
        return move

    # -- the line search ---------------------------------------------------------------
    def place_on_line(self, alpha: float, h: float, move_velocity: bool = False):
        """The free vertices at alpha on the line from the iterate saved in the Newton
        buffers ("x", "v") along ``self.dv``: x = x_start + alpha h dv and, with
        move_velocity, v = v_start + alpha dv."""
        nb = self._nb
        m = self.model
        wp.launch(cgk.line_point, dim=self.num_dofs, device=self.device,
                  inputs=[m.positions, m.velocities, nb["x"], nb["v"], self.dv, self.operator.mask, alpha, h,
                          1 if move_velocity else 0])

    def line_search(self, merit, phi0: float, pred: float, h: float, *, move_velocity: bool,
                    slope=None, halvings: int = MAX_HALVINGS) -> LineSearchResult:
        """From the iterate saved in the Newton buffers ("x", "v") along ``self.dv``:
        the first alpha in 1, 1/2, ..., 2^-halvings with merit(alpha) <= phi0 - ARMIJO
        alpha pred (pred = b . dv > 0, the predicted decrease). ``merit(alpha)`` ->
        (Phi, scale) at the positions already set; ``slope()`` -> b . dv there (minus h
        times Phi's slope), for a change within the rounding noise (accepted when > 0).
        The state is left at the point accepted, or at the start when none is."""
        nb = self._nb
        m = self.model
        alpha = 1.0
        for trial in range(1, halvings + 2):
            self.place_on_line(alpha, h, move_velocity)
            phi, scale = merit(alpha)
            if phi <= phi0 - ARMIJO * alpha * pred:
                return LineSearchResult(True, alpha, phi, trial, False)
            if slope is not None and abs(phi - phi0) <= ENERGY_NOISE * scale and slope() > 0.0:
                return LineSearchResult(True, alpha, phi, trial, True)
            alpha *= 0.5
        wp.copy(m.positions, nb["x"])
        if move_velocity:
            wp.copy(m.velocities, nb["v"])
        return LineSearchResult(False, 0.0, phi0, halvings + 1, False)

    def forcing(self, residual: float, previous: float | None) -> float:
        """Relative CG tolerance of the next direction (inexact Newton; Eisenstat &
        Walker's choice 2): (residual / previous)^2, within [the simulator's
        tolerance, FORCING_MAX]; FORCING_MAX for the first. A direction need not be
        more accurate than the step's own progress."""
        if previous is None or not previous > 0.0:
            return max(self.tolerance, FORCING_MAX)
        return min(FORCING_MAX, max(self.tolerance, (residual / previous) ** 2))

    def save_iterate(self):
        nb = self._newton_buffers()
        wp.copy(nb["x"], self.model.positions)
        wp.copy(nb["v"], self.model.velocities)

    def descent_direction(self, b) -> float:
        """pred = b . dv over free vertices; where it is not positive (CG failed to
        give a descent direction), dv becomes block Jacobi's S P^-1 b."""
        pred = self._free_dot(b, self.dv)
        if pred > 0.0:
            return pred
        wp.launch(cgk.precondition, dim=self.num_dofs, inputs=[self.operator.pinv, b, self.operator.mask, self.dv],
                  device=self.device)
        return self._free_dot(b, self.dv)
