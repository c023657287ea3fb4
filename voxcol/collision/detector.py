"""CollisionDetector (the interface) and VoxelDetector (the paper's voxel model)."""

from __future__ import annotations

import logging
from typing import Protocol, runtime_checkable

import numpy as np
import warp as wp

from .. import _checks
from ..kernels import contact_query as query_kernels
from ..kernels import voxel_grid as grid_kernels
from .initializer import MODES
from .voxel_data import VoxelData

log = logging.getLogger("voxcol.collision")

MIN_CAPACITY = 1024


@runtime_checkable
class CollisionDetector(Protocol):
    """Finds the contacts of one body pair each substep, on the device, without a sync.

    After ``detect`` the ``contacts`` struct (``voxcol.kernels.contact_query.Contacts``)
    holds the pairs (index in A, index in B) and, per B surface vertex, its nearest A
    partner; ``check_overflow`` is called once per frame and returns True when the
    frame must be recomputed because the pair capacity was too small (it has grown).
    """

    contacts: query_kernels.Contacts

    def detect(self, positions_a: wp.array, positions_b: wp.array) -> None: ...

    def check_overflow(self) -> bool: ...


class VoxelDetector:
    """Counting-sort voxel detection of B's vertices against A's.

    data: the pair's VoxelData; vertices_a, vertices_b: int32 device arrays of the
    vertices that take part (the bodies' surface vertices); radius: contact radius
    r [m]; mode: "radius" (every A vertex closer than r, searched in the B vertex's
    voxel and its 26 neighbours) or "voxel" (the paper's rule: a B vertex whose own
    voxel holds an A vertex collides with the nearest one there, no distance test);
    capacity: pairs held per substep (default: the number of B vertices in "voxel"
    mode, which cannot overflow, else max(1024, 4 per B vertex)); track_anchor: move
    the grid to the centre of A's bounding box in every ``detect`` (on the device);
    when False, ``data.bounds`` is left as the caller set it.

    Each ``detect`` launches: the box of A (2 kernels), the count per voxel with the
    rank returned by the atomic add, an exclusive scan into offsets, the scatter
    into voxel order, then the query over B. B's vertices go through the same
    counting sort first (those outside the grid into one extra cell at the end), so
    the query visits them voxel by voxel and reads A's rows from cache: on one CPU
    thread that is worth more than the sort costs. Nothing is allocated and nothing
    is read back; overflow is reported through ``contacts.needed``.
    """

    def __init__(self, data: VoxelData, vertices_a: wp.array, vertices_b: wp.array, radius, *,
                 mode: str = "radius", capacity=None, track_anchor: bool = True):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.radius = _checks.positive("radius", radius)
        self.vertices_a = vertices_a
        self.vertices_b = vertices_b
        self.num_a = int(vertices_a.shape[0])
        self.num_b = int(vertices_b.shape[0])
        self.track_anchor = bool(track_anchor)
        self.device = data.device
        self.set_data(data)
        if capacity is None:
            capacity = max(self.num_b, 1) if mode == "voxel" else max(MIN_CAPACITY, 4 * self.num_b)
        self.capacity = _checks.positive_int("capacity", capacity)
        d = self.device
        c = query_kernels.Contacts()
        c.count = wp.zeros(1, dtype=wp.int32, device=d)
        c.needed = wp.zeros(1, dtype=wp.int32, device=d)
        c.nearest = wp.full(max(self.num_b, 1), -1, dtype=wp.int32, device=d)
        c.nearest_distance = wp.full(max(self.num_b, 1), -1.0, dtype=float, device=d)
        self.contacts = c
        nb = max(self.num_b, 1)
        self._cell_of_b = wp.zeros(nb, dtype=wp.int32, device=d)
        self._rank_b = wp.zeros(nb, dtype=wp.int32, device=d)
        self._order_b = wp.zeros(nb, dtype=wp.int32, device=d)
        self._sorted_positions_b = wp.zeros(nb, dtype=wp.vec3, device=d)
        self._outside_b = wp.zeros(1, dtype=wp.int32, device=d)
        self._allocate_pairs(self.capacity)
        self.regrowths = 0
        self.outside_a = 0
        self.box_max = np.zeros(3)
        self.warn_outside = True
        self._warned_outside = False

    def set_data(self, data: VoxelData) -> None:
        """Use ``data`` (a grid for the same A vertices, e.g. a larger one) from the
        next ``detect`` on; B's counting sort is resized to its voxels."""
        if self.num_a > data.num_slots:
            raise ValueError(f"vertices_a holds {self.num_a} vertices, the VoxelData only {data.num_slots} slots")
        if self.mode == "radius" and data.voxel_size < self.radius:
            raise ValueError(f"voxel size {data.voxel_size:.6g} m must be at least radius {self.radius:.6g} m "
                             "in 'radius' mode")
        self.data = data
        self._counts_b = wp.zeros(data.num_voxels + 1, dtype=wp.int32, device=self.device)
        self._offsets_b = wp.zeros(data.num_voxels + 1, dtype=wp.int32, device=self.device)

    def _allocate_pairs(self, capacity: int):
        self.capacity = capacity
        self.contacts.pairs = wp.zeros(capacity, dtype=wp.vec2i, device=self.device)
        self.contacts.distance = wp.zeros(capacity, dtype=float, device=self.device)

    # -- the step ---------------------------------------------------------------
    def detect(self, positions_a: wp.array, positions_b: wp.array, query: bool = True) -> None:
        """Rebuild A's voxel lists at the current positions and query B's vertices
        (only the former when ``query`` is False: a rule that searches on its own)."""
        data, d = self.data, self.device
        self.contacts.count.zero_()
        if self.num_a:
            if self.track_anchor:
                wp.launch(grid_kernels.reset_bounds, dim=1, inputs=[data.bounds], device=d)
                wp.launch(grid_kernels.accumulate_bounds, dim=self.num_a,
                          inputs=[positions_a, self.vertices_a, data.bounds], device=d)
            data.counts.zero_()
            data.escapes.zero_()
            wp.launch(grid_kernels.count_vertices, dim=self.num_a, device=d,
                      inputs=[data.grid, data.bounds, positions_a, self.vertices_a, data.counts, data.cell_of,
                              data.rank, -1, data.dropped, data.half_axis, data.half_sign, data.escapes,
                              data.escapes_max, data.box_max])
            wp.utils.array_scan(data.counts, data.offsets, inclusive=False)
            wp.launch(grid_kernels.scatter_vertices, dim=self.num_a, device=d,
                      inputs=[positions_a, self.vertices_a, data.cell_of, data.rank, data.offsets,
                              1 if data.copy_positions else 0],
                      outputs=[data.sorted_index, data.sorted_positions])
        else:
            data.counts.zero_()
            data.offsets.zero_()
        if not self.num_b or not query:
            return
        self._counts_b.zero_()
        wp.launch(grid_kernels.count_vertices, dim=self.num_b, device=d,
                  inputs=[data.grid, data.bounds, positions_b, self.vertices_b, self._counts_b, self._cell_of_b,
                          self._rank_b, data.num_voxels, self._outside_b, -1, 0, data.escapes, data.escapes_max,
                          data.box_max])
        wp.utils.array_scan(self._counts_b, self._offsets_b, inclusive=False)
        wp.launch(grid_kernels.scatter_order, dim=self.num_b, device=d,
                  inputs=[positions_b, self.vertices_b, self._cell_of_b, self._rank_b, self._offsets_b],
                  outputs=[self._order_b, self._sorted_positions_b])
        if self.mode == "radius":
            c = self.contacts
            wp.launch(query_kernels.query_radius, dim=data.num_voxels + 1, device=d,
                      inputs=[data.grid, data.counts, data.offsets, data.sorted_index, data.sorted_positions,
                              1 if data.copy_positions else 0, positions_a, self._counts_b, self._offsets_b,
                              self._order_b, self._sorted_positions_b, self.vertices_b, self.radius, c.pairs,
                              c.distance, c.count, c.needed, c.nearest, c.nearest_distance])
        else:
            wp.launch(query_kernels.query_voxel, dim=self.num_b, device=d,
                      inputs=[data.grid, data.bounds, data.sorted, positions_a, self._order_b,
                              self._sorted_positions_b, self.vertices_b, self.contacts])

    # -- once per frame ---------------------------------------------------------
    def check_overflow(self) -> bool:
        """Read the overflow flag (one device read); on overflow double the capacity
        until it holds what was needed, clear the flag, log it, and return True:
        the caller must recompute the frame.

        Also reads, and clears for the next frame, how many A vertices were outside
        the grid since the last check (``outside_a``: the most in one ``detect``; a
        half grid's far half does not count) and A's largest box since then
        (``box_max`` [m] per axis). ``Collision`` grows the grid and redoes the frame
        when ``outside_a`` > 0; a bare detector warns once (``warn_outside``)."""
        needed = int(self.contacts.needed.numpy()[0])
        data = self.data
        self.outside_a = int(data.escapes_max.numpy()[0])
        self.box_max = data.box_max.numpy()[0].astype(np.float64)
        data.escapes_max.zero_()
        data.box_max.zero_()
        if self.outside_a and self.warn_outside and not self._warned_outside:
            self._warned_outside = True
            log.warning("%d vertices of body A left its voxel grid %s: contacts there are missed; give a "
                        "larger growth or extent", self.outside_a, data)
        if needed <= self.capacity:
            return False
        old = self.capacity
        new = old
        while new < needed:
            new *= 2
        self._allocate_pairs(new)
        self.contacts.needed.zero_()
        self.regrowths += 1
        log.info("contact capacity %d overflowed (%d pairs needed): grown to %d, recomputing the frame",
                 old, needed, new)
        return True

    # -- host views (each reads the device) ------------------------------------------
    @property
    def num_contacts(self) -> int:
        """Pairs found in the last ``detect`` (at most the capacity)."""
        return min(int(self.contacts.count.numpy()[0]), self.capacity)

    @property
    def overflowed(self) -> bool:
        return int(self.contacts.count.numpy()[0]) > self.capacity

    def pairs(self) -> np.ndarray:
        """(K, 2) int64: rows (index in A, index in B) in the bodies' numbering."""
        return self.contacts.pairs.numpy()[: self.num_contacts].astype(np.int64)

    def distances(self) -> np.ndarray:
        """(K,) [m], matching ``pairs``."""
        return self.contacts.distance.numpy()[: self.num_contacts].astype(np.float64)

    def nearest(self) -> np.ndarray:
        """Per B vertex of ``vertices_b``: its nearest A partner, or -1."""
        return self.contacts.nearest.numpy()[: self.num_b].astype(np.int64)
