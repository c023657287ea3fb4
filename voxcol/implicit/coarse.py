"""The two-level preconditioner: block Jacobi plus an exact solve on aggregates' translations.

Each aggregate, a block of ``edge`` x ``edge`` x ``edge`` lattice spacings of a body's
rest shape, contributes its rigid translation as three coarse unknowns (P maps them
to the vertices). The Galerkin matrix P^T A P is assembled on the device from the
terms' Jacobian data (``voxcol.kernels.coarse``), the fill pressure's rank-one part
on the host, and inverted densely; its correction P A_c^-1 P^T r is added to block
Jacobi's (additive two-level), so the smooth modes, which block Jacobi resolves
slowly, are solved directly. The inverse is rebuilt when the mask or the step's
coefficients change, and every ``refresh`` frames (a stale one is still a valid SPD
preconditioner).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import coarse as coarse_kernels


class RebuildSchedule:
    """When a preconditioner's matrices are rebuilt: at the next assembly after
    ``stale`` is set, which every ``refresh`` ``step()`` calls do (``start_frame``);
    ``key`` is the (cm, ck, cc) they were built for."""

    def __init__(self, refresh: int):
        self.refresh = int(refresh)
        self.stale = True  # rebuild at the next assembly
        self.key = None
        self.frames_since_rebuild = 0

    def start_frame(self):
        """A ``step()`` call: every ``refresh`` of them the matrices are rebuilt."""
        self.frames_since_rebuild += 1
        if self.frames_since_rebuild >= self.refresh:
            self.stale = True
            self.frames_since_rebuild = 0


class TwoLevel(RebuildSchedule):
    """The coarse level of an ``Operator``.

    edge: aggregate edge in lattice spacings, grown by half until 3 x aggregates <=
    max_unknowns; refresh: ``step()`` calls between rebuilds of the coarse matrix.
    After ``update``: ``aggregate`` (vertex -> aggregate, -1 for constrained),
    ``num_aggregates``, ``edge`` (the one used), ``matrix`` and ``inverse``.
    """

    def __init__(self, op, edge: float, max_unknowns: int, refresh: int):
        super().__init__(refresh)
        self.op = op
        self.requested_edge = float(edge)
        self.edge = float(edge)
        self.max_unknowns = int(max_unknowns)
        self.aggregate = None
        self.aggregate_mask = None
        self.num_aggregates = 0
        self.host_updates: list = []  # terms.RankOne, from the rank-one terms' coarse()

    def update(self, cm: float, ck: float, cc: float):
        """After the operator's assembly: new aggregates when a vertex was freed or
        constrained, a new matrix when stale or the coefficients changed."""
        if self.aggregate is None or not np.array_equal(self.op.mask.numpy() > 0, self.aggregate_mask):
            self.build_aggregates()
            self.stale = True
        if self.stale or self.key != (cm, ck, cc):
            self.assemble(cm, ck, cc)
            self.stale, self.key = False, (cm, ck, cc)

    def build_aggregates(self):
        """Blocks of ``edge`` lattice spacings of each body's rest shape; constrained
        vertices (mask 0) belong to none."""
        op = self.op
        free = op.mask.numpy() > 0
        edge = self.requested_edge
        while True:
            aggregate = np.full(op.num_dofs, -1, np.int64)
            count = 0
            for b in op.model.bodies:
                o, n = b.offset, b.num_vertices
                xr = b.rest_positions.numpy().astype(np.float64)
                key = np.floor((xr - xr.min(axis=0)) / (edge * float(b.spacing)) + 1e-9).astype(np.int64)
                ids = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
                f = free[o:o + n]
                used, ids_free = np.unique(ids[f], return_inverse=True)
                aggregate[o:o + n][f] = count + ids_free
                count += len(used)
            if 3 * count <= self.max_unknowns:
                break
            edge *= 1.5
        self.num_aggregates = count
        self.edge = edge
        d = op.device
        self.aggregate = wp.array(aggregate.astype(np.int32), dtype=wp.int32, device=d)
        self.aggregate_mask = free.copy()
        m = 3 * max(count, 1)
        self.matrix = wp.zeros((m, m), dtype=float, device=d)
        self.inverse = wp.zeros((m, m), dtype=float, device=d)
        self.rc = wp.zeros(m, dtype=float, device=d)
        self.ec = wp.zeros(m, dtype=float, device=d)

    def assemble(self, cm, ck, cc):
        """P^T A P from the assembled Jacobian data, inverted on the host."""
        op = self.op
        d, agg, ac = op.device, self.aggregate, self.matrix
        ac.zero_()
        wp.launch(coarse_kernels.coarse_mass, dim=op.num_dofs, inputs=[op.mass, agg, cm, ac], device=d)
        for term in op.element_terms:
            term.coarse(op, cm, ck, cc)
        if op.num_slots:
            wp.launch(coarse_kernels.coarse_contacts, dim=op.num_slots, inputs=[op.contact_jac, agg, ck, cc, ac],
                      device=d)
        if not self.num_aggregates:  # nothing free: every aggregate index is -1 and the correction adds nothing
            self.inverse.zero_()
            return
        self.host_updates = []
        for term in op.rank_one_terms:
            term.coarse(op, cm, ck, cc)
        a = ac.numpy().astype(np.float64)
        for update in self.host_updates:
            a += update.dense()
        self.inverse.assign(np.linalg.inv(0.5 * (a + a.T)).astype(np.float32))

    def solve_op(self):
        """ec = A_c^-1 rc, as a callable."""
        d, rc, ec = self.op.device, self.rc, self.ec
        if d.is_cpu:  # zero-copy views; einsum's loop, not BLAS, whose spinning threads would take the second core
            inverse, rc_np, ec_np = self.inverse.numpy(), rc.numpy(), ec.numpy()
            return lambda: np.einsum("ij,j->i", inverse, rc_np, out=ec_np)
        return lambda: wp.launch(coarse_kernels.coarse_solve, dim=rc.shape[0], inputs=[self.inverse, rc, ec],
                                 device=d)

    def start(self, ws):
        """The first direction's correction (``PCG.solve``: z is block Jacobi's)."""
        self.correct(ws.r, ws.z, ws.sc)

    def restricted(self, g) -> np.ndarray:
        """P^T g (a (num_dofs,) vec3 device array), flat (float64)."""
        self.rc.zero_()
        wp.launch(coarse_kernels.restrict, dim=self.op.num_dofs, inputs=[g, self.aggregate, self.rc],
                  device=self.op.device)
        return self.rc.numpy().astype(np.float64)

    def correct(self, r, z, sc, scale: float = 1.0):
        """z += scale P A_c^-1 P^T r, and its part of r.z into the CG scalars ``sc``.
        The CG loop runs the same steps fused into its update and direction kernels
        (``iteration_ops``)."""
        op = self.op
        self.rc.zero_()
        op.op(coarse_kernels.restrict, op.num_dofs, [r, self.aggregate, self.rc], False)
        self.solve_op()()
        op.op(coarse_kernels.prolong_add, op.num_dofs, [self.ec, self.aggregate, r, z, scale, sc], False)

    def iteration_ops(self, ws, dv) -> list:
        """The recorded update and direction of one CG iteration with the coarse
        correction fused in (restrict in the update, prolong in the direction)."""
        op, agg, rc, ec = self.op, self.aggregate, self.rc, self.ec
        n = op.num_dofs
        return [rc.zero_,
                op.op(coarse_kernels.cg_update_restrict, n, [ws.p, ws.ap, op.pinv, ws.sc, dv, ws.r, ws.z, agg, rc],
                      True),
                self.solve_op(),
                op.op(coarse_kernels.coarse_dot, 1, [rc, ec, ws.sc], True),
                op.op(coarse_kernels.cg_direction_prolong, n, [ws.z, ec, agg, ws.sc, ws.p], True)]
