"""Force terms: one class per physical term, each providing everything a solver needs.

A term provides, together (``ForceTerm`` lists the methods):

* ``add_forces(measure)``: its forces [N] at the current state, added into its
  bodies' ``forces`` (``measure``: also into the term's own per-frame metric, if any);
* ``energy()``: its potential energy [J] at the current state;
* ``stability_rows(body)``: its Gershgorin row sums on that body's vertices, the
  stiffness [N/m] and damping [N*s/m] that the explicit stability bound adds up;
* for the implicit integrator (``voxcol.implicit.Operator`` calls these, with the
  model's global vertex numbering): ``assemble`` (Jacobian data at the current state
  and its 3x3 diagonal blocks), ``product_ops`` (its part of y = (ck K + cc C) p),
  ``coarse`` (its part of the two-level preconditioner's Galerkin matrix).

``jacobian_kind`` says how the operator holds the term's Jacobian: ELEMENT terms
(springs, cells) keep per-element data of their own; SLOTS terms (contacts, walls)
write ``slot_count()`` rows of the operator's shared contact slot table, multiplied
by one kernel; RANK_ONE terms (a fill pressure) are dense rank-one blocks. The
operator assembles ELEMENT, then SLOTS, then RANK_ONE terms, each in the order given.

The simulator's step is the list of its terms (``Simulator.terms``): the springs,
then the collisions, the cell volume terms, walls and fill pressures. Adding a term
is one class with these methods (see the README, "How to add a force term").
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
import warp as wp

from .kernels import cells as cell_kernels
from .kernels import coarse as coarse_kernels
from .kernels import implicit as ik
from .kernels import springs as spring_kernels
from .parallel import split_range


class RankOne:
    """A rank-one term's coarse matrix k u u^T (``ForceTerm.coarse`` of a RANK_ONE
    term): its ``coefficient`` k and restricted ``vector`` u (flat, float64), so a
    dense inverse can take it by Sherman-Morrison instead of a new inversion."""

    __slots__ = ("coefficient", "vector")

    def __init__(self, coefficient: float, vector: np.ndarray):
        self.coefficient, self.vector = float(coefficient), vector

    def dense(self) -> np.ndarray:
        return self.coefficient * np.outer(self.vector, self.vector)


class JacobianKind(IntEnum):
    """How the implicit operator holds a term's Jacobian (see the module docstring)."""

    NONE = 0
    ELEMENT = 1
    SLOTS = 2
    RANK_ONE = 3


class ForceTerm:
    """The interface of a force term; subclasses override what applies to them.

    ``bodies``: the bodies it acts on. The defaults describe a term without energy,
    stiffness or Jacobian (a pure measurement would not be a term at all).
    """

    name = ""
    jacobian_kind = JacobianKind.NONE
    measures = False  # True: add_forces(measure=True) also samples a per-frame metric of its own

    def bodies(self) -> tuple:
        return ()

    def add_forces(self, measure: bool = True) -> None:
        raise NotImplementedError(f"{type(self).__name__} must add its forces")

    def energy(self) -> float:
        """Potential energy [J] at the current state."""
        raise NotImplementedError(f"{type(self).__name__} must report its energy")

    def stability_rows(self, body) -> tuple[np.ndarray | float, np.ndarray | float] | None:
        """(stiffness row sums [N/m], damping row sums [N*s/m]) on ``body``'s vertices
        (arrays of its size or scalars), or None when the term does not touch it."""
        return None

    # -- implicit ------------------------------------------------------------------
    def slot_count(self) -> int:
        """Rows of the operator's contact slot table this term writes (SLOTS terms)."""
        return 0

    def assemble(self, op, base: int, cm: float, ck: float, cc: float, forces=None) -> None:
        """Jacobian data at the current state; adds ck K + cc C's diagonal blocks into
        ``op.pdiag``. SLOTS terms write slots ``base .. base + slot_count() - 1``."""

    def product_ops(self, op, thread: int, p, y, ck: float, cc: float, record: bool) -> list:
        """Its part of y += (ck K + cc C) p on ``thread`` (see ``Operator.op``)."""
        return []

    def coarse(self, op, cm: float, ck: float, cc: float) -> None:
        """Its part of P^T A P into ``op.coarse_level.matrix`` (device) or, for rank-one
        terms, a ``RankOne`` into ``op.coarse_level.host_updates``."""


def summed_energy(kernel, dim: int, inputs: list, device) -> float:
    """Sum [J] of a kernel's per-element energies (its last argument, one per thread),
    added in float64 on the host."""
    if dim == 0:
        return 0.0
    out = wp.zeros(dim, dtype=float, device=device)
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=[out], device=device)
    return float(out.numpy().astype(np.float64).sum())


class SpringTerm(ForceTerm):
    """Every spring of a model (``voxcol.kernels.springs``): law, Kelvin-Voigt damping.

    Both integrators launch it over the model's global springs cut into thread
    ranges (``voxcol.parallel.spring_cuts``); the implicit operator keeps Jacobian
    data n, k_t, T/L per spring (``kernels.implicit``).
    """

    name = "springs"
    jacobian_kind = JacobianKind.ELEMENT

    def __init__(self, model):
        self.model = model
        # A callable returning a ``WorkerPool`` to split ``energy`` over (CPU), or None:
        # set by the implicit simulator, which calls it from its own thread alone.
        self.energy_pool = None
        self._energies = None

    def bodies(self) -> tuple:
        return tuple(self.model.bodies)

    def launch_range(self, lo: int, hi: int, out, record: bool = False):
        """Forces of the model's springs lo..hi-1 (global numbering) into ``out``."""
        m = self.model
        s = m.springs if (lo, hi) == (0, m.num_springs) else spring_slice(m.springs, lo, hi)
        return wp.launch(spring_kernels.accumulate_spring_forces, dim=hi - lo, inputs=[s, m.positions, m.velocities],
                         outputs=[out], device=m.device, record_cmd=record)

    def add_forces(self, measure: bool = True) -> None:
        if self.model.num_springs:
            self.launch_range(0, self.model.num_springs, self.model.forces)

    def energy(self) -> float:
        """Every spring's energy [J], summed in float64 in spring order; with
        ``energy_pool`` the springs' energies are computed in ranges, one a thread (each
        spring writes its own entry: the same sum bit for bit)."""
        m = self.model
        pool = self.energy_pool() if self.energy_pool is not None else None
        if pool is None or pool.size == 1 or m.num_springs < pool.size:
            return summed_energy(spring_kernels.spring_energies, m.num_springs, [m.springs, m.positions], m.device)
        if self._energies is None:
            self._energies = wp.zeros(m.num_springs, dtype=float, device=m.device)
        out = self._energies
        ranges = split_range(m.num_springs, [1.0] * pool.size)
        pool.run([lambda lo=lo, hi=hi: wp.launch(spring_kernels.spring_energies, dim=hi - lo, device=m.device,
                                                 inputs=[spring_slice(m.springs, lo, hi), m.positions],
                                                 outputs=[out[lo:hi]]) if hi > lo else None
                  for lo, hi in ranges])
        return float(out.numpy().astype(np.float64).sum())

    def stability_rows(self, body):
        """Per vertex: sum of 2 k_t and 2 c over its springs, k_t each spring's tangent
        at its material's ``strain_limit`` (a spring's blocks k n n^T give a row sum of
        at most k on the diagonal and k off it, hence 2k)."""
        pairs = body.spring_pairs_np
        k = body.springs.stiffness.numpy().astype(np.float64) * body.spring_tangent_factor_np
        c = body.springs.damping.numpy().astype(np.float64)
        n = body.num_vertices
        ks = np.bincount(pairs[:, 0], weights=2 * k, minlength=n) + np.bincount(pairs[:, 1], weights=2 * k, minlength=n)
        cs = np.bincount(pairs[:, 0], weights=2 * c, minlength=n) + np.bincount(pairs[:, 1], weights=2 * c, minlength=n)
        return ks, cs

    # -- implicit ------------------------------------------------------------------
    def assemble(self, op, base, cm, ck, cc, forces=None):
        m = self.model
        if not m.num_springs:
            return
        sd, sj = m.springs, op.spring_jac
        wp.launch(ik.spring_jacobians, dim=m.num_springs, device=op.device,
                  inputs=[sd.pairs, sd.rest_length, sd.stiffness, sd.damping, sd.law, sd.law_params, op.x,
                          op.v, 1 if op.psd else 0, ck, cc, sj.n, sj.ks, sj.kg, op.pdiag,
                          forces if forces is not None else op.no_forces])

    def product_ops(self, op, thread, p, y, ck, cc, record):
        pairs, n, ks, kg, c = op.spring_ranges[thread]
        if not pairs.shape[0]:
            return []
        return [op.op(ik.spring_product, pairs.shape[0], [pairs, n, ks, kg, c, p, ck, cc, y], record)]

    def coarse(self, op, cm, ck, cc):
        m = self.model
        if m.num_springs:
            sj = op.spring_jac
            wp.launch(coarse_kernels.coarse_springs, dim=m.num_springs, device=op.device,
                      inputs=[m.springs.pairs, sj.n, sj.ks, sj.kg, sj.c, op.coarse_level.aggregate, ck, cc,
                              op.coarse_level.matrix])


class CellVolumeTerm(ForceTerm):
    """The cell volume stiffness of every body whose materials have poisson_ratio > 1/4
    (``voxcol.kernels.cells``: U = K V0 (V/V0 - 1)^2 / 2 per cell)."""

    name = "cell volume"
    jacobian_kind = JacobianKind.ELEMENT

    def __init__(self, model):
        self.model = model

    def bodies(self) -> tuple:
        return tuple(b for b in self.model.bodies if b.name in self.model.cell_ranges)

    def add_forces(self, measure: bool = True) -> None:
        m = self.model
        wp.launch(cell_kernels.accumulate_cell_volume_forces, dim=m.num_cells, inputs=[m.cells, m.positions],
                  outputs=[m.forces], device=m.device)

    def energy(self) -> float:
        m = self.model
        return summed_energy(cell_kernels.cell_energies, m.num_cells, [m.cells, m.positions], m.device)

    def stability_rows(self, body):
        """The Hessian's row bound at rest (``Body.cell_stiffness_bound_np``)."""
        if body.name not in self.model.cell_ranges:
            return None
        return body.cell_stiffness_bound_np, 0.0

    # -- implicit ------------------------------------------------------------------
    def assemble(self, op, base, cm, ck, cc, forces=None):
        m = self.model
        wp.launch(ik.cell_jacobians, dim=m.num_cells, device=op.device,
                  inputs=[m.cells.corners, m.cells.rest_volume, m.cells.modulus, op.x, 1 if op.psd else 0, ck,
                          op.cell_grad, op.cell_kv, op.cell_kp, op.pdiag])

    def product_ops(self, op, thread, p, y, ck, cc, record):
        if thread:
            return []
        m = self.model
        return [op.op(ik.cell_product, m.num_cells,
                      [m.cells.corners, op.cell_grad, op.cell_kv, op.cell_kp, op.x, p, ck, y], record)]

    def coarse(self, op, cm, ck, cc):
        m = self.model
        wp.launch(coarse_kernels.coarse_cells, dim=m.num_cells, device=op.device,
                  inputs=[m.cells.corners, op.cell_grad, op.cell_kv, op.coarse_level.aggregate, ck,
                          op.coarse_level.matrix])


def spring_slice(springs, lo: int, hi: int):
    """A Springs struct viewing springs lo..hi-1 of ``springs``."""
    s = spring_kernels.Springs()
    s.pairs = springs.pairs[lo:hi]
    s.rest_length = springs.rest_length[lo:hi]
    s.stiffness = springs.stiffness[lo:hi]
    s.damping = springs.damping[lo:hi]
    s.law = springs.law[lo:hi]
    s.law_params = springs.law_params[lo:hi]
    return s
