"""Preconditioned conjugate gradients on the free degrees of freedom of an Operator.

The iteration's scalars stay on the device (``sc``, indexed by
``voxcol.kernels.implicit.CGScalar``), so an iteration never waits for the host; its
launches are recorded once per solve and replayed; the residual is read every
``check_every`` iterations (free on the CPU, a synchronisation on CUDA).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..kernels import cg as cgk
from ..kernels.cg import CGScalar

SOLVERS = ("pcg", "warp")


class Workspace:
    """The vectors and scalars of one CG solve over ``n`` vertices: residual ``r``,
    preconditioned residual ``z``, direction ``p``, product ``ap``; ``sc`` the scalars
    (``CGScalar``), ``hist`` r.r after each iteration, ``count`` iterations done."""

    def __init__(self, n: int, max_iterations: int, device):
        f3 = lambda: wp.zeros(n, dtype=wp.vec3, device=device)  # noqa: E731
        self.r, self.z, self.p, self.ap = f3(), f3(), f3(), f3()
        self.sc = wp.zeros(cgk.NUM_CG_SCALARS, dtype=float, device=device)
        self.count = wp.zeros(1, dtype=wp.int32, device=device)
        self.hist = wp.zeros(max_iterations + 1, dtype=float, device=device)

    def scalar(self, which: CGScalar) -> float:
        """One scalar, read on the host."""
        return float(self.sc.numpy()[which])


class PCG:
    """Solves S A S y = S (b - A dv0) for the free part of dv (S the mask filter).

    tolerance: relative residual |r| / |b_f| at which it stops; atol: absolute floor
    [N*s]; max_iterations; check_every: iterations between host reads of the
    residual; solver: "pcg" (these kernels) or "warp" (``warp.optim.linear.cg``
    with a LinearOperator, the same operator and preconditioner).
    """

    def __init__(self, op, *, tolerance: float, atol: float, max_iterations: int, check_every: int,
                 solver: str = "pcg"):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.op = op
        self.tolerance, self.atol = tolerance, atol
        self.max_iterations, self.check_every, self.solver = max_iterations, check_every, solver
        self.ws = Workspace(op.num_dofs, max_iterations, op.device)

    def _start(self, b, x, reference: int, cm, ck, cc):
        """r = S (b - A x), z = p = P r and their scalars (A x skipped for x = None)."""
        op, ws = self.op, self.ws
        if x is not None:
            op.product(x, ws.ap, cm, ck, cc)
        wp.launch(cgk.residual_start, dim=op.num_dofs, device=op.device,
                  inputs=[b, ws.ap, op.mask, op.pinv, reference, ws.r, ws.z, ws.p, ws.sc])

    def solve(self, b, dv, cm: float, ck: float, cc: float, warm: bool,
              zero_start: bool = False) -> tuple[int, float, bool]:
        """dv: on entry the prescribed velocity changes of constrained vertices and the
        start value of the free ones; on exit the solution. Returns (iterations,
        relative residual, converged). The reference norm is that of the right-hand
        side less the prescribed part alone. zero_start: the caller zeroed dv and
        prescribed nothing (a load step's direction), so A z_p = 0 is not formed (a
        product of zeros: the same residual, up to the sign of a zero)."""
        op, ws = self.op, self.ws
        d, n = op.device, op.num_dofs
        # |S (b - A z_p)|^2, z_p = the constrained part of dv.
        wp.launch(cgk.zero_scalars, dim=1, inputs=[ws.sc, ws.count], device=d)
        if zero_start:
            ws.ap.zero_()
            self._start(b, None, 1, cm, ck, cc)
        else:
            wp.copy(ws.z, dv)
            wp.launch(cgk.mask_vector, dim=n, inputs=[ws.z, op.mask, 0], device=d)
            self._start(b, ws.z, 1, cm, ck, cc)
        ref_sq = ws.scalar(CGScalar.REFERENCE)
        if not ref_sq > self.atol ** 2:
            wp.launch(cgk.mask_vector, dim=n, inputs=[dv, op.mask, 0], device=d)
            return 0, 0.0, True
        if self.solver == "warp":
            return self._solve_warp(b, dv, cm, ck, cc, ref_sq)
        wp.launch(cgk.zero_scalars, dim=1, inputs=[ws.sc, ws.count], device=d)
        self._start(b, dv if warm else None, 0, cm, ck, cc)
        level = op.coarse_level
        if level is not None:
            level.start(ws)
            wp.copy(ws.p, ws.z)
        tol_sq = max(self.tolerance ** 2 * ref_sq, self.atol ** 2)
        rr = ws.scalar(CGScalar.RR)
        if rr <= tol_sq:
            return 0, math.sqrt(rr / ref_sq), True
        # One iteration's launches, recorded once per solve and replayed.
        iteration = [op.op(cgk.cg_roll, 1, [ws.sc], True)]
        iteration += op.product_ops(ws.p, ws.ap, cm, ck, cc, record=True, filter_dot=(ws.p, ws.sc))
        if level is not None:
            iteration += level.iteration_ops(ws, dv)
        else:
            iteration.append(op.op(cgk.cg_update, n, [ws.p, ws.ap, op.pinv, ws.sc, dv, ws.r, ws.z], True))
            iteration.append(op.op(cgk.cg_direction, n, [ws.z, ws.sc, ws.p], True))
        iteration.append(op.op(cgk.cg_record, 1, [ws.sc, ws.hist, ws.count], True))
        it = 0
        while it < self.max_iterations:
            for step in iteration:
                step()
            it += 1
            if it % self.check_every == 0 or it == self.max_iterations:
                if ws.scalar(CGScalar.RR) <= tol_sq:
                    break
        hist = ws.hist.numpy()[: min(it, len(ws.hist))]
        ok = np.flatnonzero(hist <= tol_sq)
        if len(ok):
            return int(ok[0]) + 1, math.sqrt(float(hist[ok[0]]) / ref_sq), True
        return it, math.sqrt(float(hist[-1]) / ref_sq), False

    def _solve_warp(self, b, dv, cm, ck, cc, ref_sq):
        from warp.optim.linear import LinearOperator, cg

        op, ws = self.op, self.ws
        d, n = op.device, op.num_dofs

        def matvec(xv, yv, zv, alpha, beta):
            # z = alpha S A S x + beta y
            wp.copy(ws.z, xv)
            wp.launch(cgk.mask_vector, dim=n, inputs=[ws.z, op.mask, 1], device=d)
            op.product(ws.z, ws.ap, cm, ck, cc)
            wp.launch(cgk.masked_axpby, dim=n, inputs=[ws.ap, yv, op.mask, alpha, beta, zv], device=d)

        scratch = wp.zeros(cgk.NUM_CG_SCALARS, dtype=float, device=d)

        def precond(xv, yv, zv, alpha, beta):
            wp.launch(cgk.block_axpby, dim=n, inputs=[op.pinv, xv, yv, alpha, beta, zv], device=d)
            if op.coarse_level is not None:
                op.coarse_level.correct(xv, zv, scratch, scale=alpha)

        A = LinearOperator((n, n), wp.vec3, d, matvec)
        M = LinearOperator((n, n), wp.vec3, d, precond)
        # Unknown: the free part y of dv; right-hand side S (b - A dv_start).
        self._start(b, dv, 0, cm, ck, cc)
        y = wp.zeros(n, dtype=wp.vec3, device=d)
        atol = max(self.tolerance * math.sqrt(ref_sq), self.atol)
        it, res, _ = cg(A, ws.r, y, tol=None, atol=atol, maxiter=self.max_iterations,
                        M=M, check_every=self.check_every, use_cuda_graph=False)
        wp.launch(cgk.add_masked, dim=n, inputs=[dv, y, op.mask], device=d)
        rel = float(res) / math.sqrt(ref_sq)
        return int(it), rel, float(res) <= atol * (1.0 + 1e-6)
