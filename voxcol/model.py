"""Model: every body's state in one set of arrays, in one global vertex numbering.

The bodies of a simulation are concatenated once, when the simulator is built: body k
owns vertices ``offset_k .. offset_k + n_k - 1`` of the model's arrays, and its own
arrays (``body.positions``, ``body.velocities``, ``body.forces``, ...) become views of
that range (Warp slices share memory, so writing through either is writing both).
Per-body work (a collision pair's voxel grid, a driver, the USD writer) keeps using
the body; whole-model work (the implicit integrator's operator, CG) uses the model's
arrays and ``model.springs`` / ``model.cells`` with global vertex indices, with no
gather or scatter between the two.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import warp as wp

from .body import Body
from .kernels import cells as cell_kernels
from .kernels import springs as spring_kernels

# Body arrays that become views of the model's (per vertex).
VERTEX_ARRAYS = ("positions", "rest_positions", "velocities", "forces", "external_forces", "masses", "inv_masses")


class Model:
    """The bodies of one simulation as one state.

    bodies: ``voxcol.Body`` objects on one device, with unique names, none of them in
    another model. After construction ``body.model`` is this model and
    ``body.offset`` its first vertex in the global numbering.

    Arrays (global numbering): positions, rest_positions, velocities [m], [m], [m/s];
    forces, external_forces [N]; masses [kg], inv_masses [1/kg]; ``springs``: a
    ``kernels.springs.Springs`` over every body's springs (pairs in global indices;
    the other fields are shared with the bodies' ``springs``); ``cells``: a
    ``kernels.cells.Cells`` of every cell volume term (corners global), or None;
    ``origin`` [m] the world point all the positions measure from (``Body.origin``,
    the same for every body).
    """

    def __init__(self, bodies: Sequence[Body]):
        self.bodies = list(bodies)
        if not self.bodies:
            raise ValueError("bodies must hold at least one Body, got none")
        names = [b.name for b in self.bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique, got {names}")
        d = self.bodies[0].device
        for b in self.bodies:
            if b.device != d:
                raise ValueError(f"all bodies must be on one device, got {d} and {b.device} ({b.name!r})")
            if b.model is not None:
                raise ValueError(f"body {b.name!r} already belongs to a model with bodies "
                                 f"{[o.name for o in b.model.bodies]}; build new bodies for another simulation")
            if not np.array_equal(b.origin, self.bodies[0].origin):
                # One frame for all: contacts, walls and the fill compare positions across bodies.
                raise ValueError(f"all bodies must measure from one origin, got {self.bodies[0].origin.tolist()} m "
                                 f"({self.bodies[0].name!r}) and {b.origin.tolist()} m ({b.name!r})")
        self.device = d
        self.origin = np.array(self.bodies[0].origin, dtype=np.float64)
        self.offsets: dict[str, int] = {}
        n = 0
        for b in self.bodies:
            self.offsets[b.name] = n
            n += b.num_vertices
        self.num_vertices = n
        for key in VERTEX_ARRAYS:
            self._concatenate(key)
        self.springs, self.spring_ranges = self._concatenate_springs()
        self.cells, self.cell_ranges = self._concatenate_cells()
        for b in self.bodies:
            b.model, b.offset = self, self.offsets[b.name]

    # -- construction ------------------------------------------------------------------
    def _concatenate(self, key: str) -> None:
        first = getattr(self.bodies[0], key)
        whole = wp.empty(self.num_vertices, dtype=first.dtype, device=self.device)
        for b in self.bodies:
            o, nb = self.offsets[b.name], b.num_vertices
            view = whole[o:o + nb]
            wp.copy(view, getattr(b, key))
            setattr(b, key, view)
        setattr(self, key, whole)

    def _concatenate_springs(self):
        """One Springs struct over every body; each body's keeps its local pairs and
        views the shared per-spring data."""
        counts = [b.num_springs for b in self.bodies]
        total = sum(counts)
        d = self.device
        s = spring_kernels.Springs()
        pairs = [b.spring_pairs_np.astype(np.int64) + self.offsets[b.name] for b in self.bodies]
        s.pairs = wp.array(np.concatenate(pairs).astype(np.int32) if total else np.zeros((0, 2), np.int32),
                           dtype=wp.vec2i, device=d)
        ranges, lo = {}, 0
        for b, c in zip(self.bodies, counts):
            ranges[b.name] = (lo, lo + c)
            lo += c
        for field in ("rest_length", "stiffness", "damping", "law", "law_params"):
            first = getattr(self.bodies[0].springs, field)
            whole = wp.empty(total, dtype=first.dtype, device=d)
            for b in self.bodies:
                a, e = ranges[b.name]
                if e > a:  # Warp has no empty slices: a body without springs keeps its empty arrays
                    view = whole[a:e]
                    wp.copy(view, getattr(b.springs, field))
                    setattr(b.springs, field, view)
            setattr(s, field, whole)
        return s, ranges

    def _concatenate_cells(self):
        """One Cells struct over every body's cell volume terms (None without any)."""
        with_cells = [b for b in self.bodies if b.cells is not None and b.num_volume_cells]
        if not with_cells:
            return None, {}
        d = self.device
        c = cell_kernels.Cells()
        corners = [b.cells.corners.numpy().astype(np.int64) + self.offsets[b.name] for b in with_cells]
        c.corners = wp.array(np.concatenate(corners).astype(np.int32), dtype=wp.int32, device=d)
        ranges, lo = {}, 0
        for b in with_cells:
            ranges[b.name] = (lo, lo + b.num_volume_cells)
            lo += b.num_volume_cells
        for field in ("rest_volume", "modulus"):
            whole = wp.empty(lo, dtype=float, device=d)
            for b in with_cells:
                a, e = ranges[b.name]
                view = whole[a:e]
                wp.copy(view, getattr(b.cells, field))
                setattr(b.cells, field, view)
            setattr(c, field, whole)
        return c, ranges

    def detach(self) -> None:
        """Give every body its own arrays again (copies of its views) and leave the
        model: for a simulator whose construction failed after joining its bodies."""
        for b in self.bodies:
            for key in VERTEX_ARRAYS:
                setattr(b, key, wp.clone(getattr(b, key)))
            for field in ("rest_length", "stiffness", "damping", "law", "law_params"):
                setattr(b.springs, field, wp.clone(getattr(b.springs, field)))
            if b.cells is not None:
                for field in ("rest_volume", "modulus"):
                    setattr(b.cells, field, wp.clone(getattr(b.cells, field)))
            b.model, b.offset = None, 0

    # -- access ------------------------------------------------------------------------
    @property
    def num_springs(self) -> int:
        return self.springs.pairs.shape[0]

    @property
    def num_cells(self) -> int:
        return 0 if self.cells is None else self.cells.corners.shape[0]

    def body(self, name: str) -> Body:
        """The body called ``name``."""
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body {name!r} in the model (have {[b.name for b in self.bodies]})")

    def __repr__(self) -> str:
        return (f"Model({len(self.bodies)} bodies, {self.num_vertices} vertices, {self.num_springs} springs, "
                f"{self.num_cells} volume cells, on {self.device})")


def model_of(bodies: Sequence[Body]) -> Model:
    """The model of exactly these bodies (in any order): the one they already share,
    else a new one."""
    bodies = list(bodies)
    model = bodies[0].model if bodies else None
    if model is not None and len(model.bodies) == len(bodies) and {id(b) for b in model.bodies} == {
            id(b) for b in bodies}:
        return model
    return Model(bodies)
