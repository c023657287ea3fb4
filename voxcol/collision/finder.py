"""ContactFinder and TriangleContactFinder: reusable two-pass contact queries on bare point sets.

Each call sorts the targets into a dense voxel grid (the detector's counting sort,
``kernels.voxel_grid``), sorts the queries into the same grid, and runs the count
pass, the scan and the write pass of ``kernels.find_pairs`` / ``kernels.point_triangle``:
the output is sized exactly and comes out sorted, with two small device reads per call
(the targets' box, to size the grid, and the total count, to size the output) and no
re-detection. Buffers are kept between calls and only grow.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import _checks
from ..kernels import find_pairs as pair_kernels
from ..kernels import point_triangle as tri_kernels
from ..kernels import voxel_grid as grid_kernels
from .initializer import DEFAULT_VOXEL_BUDGET, MODES, check_budget, grid_shape, voxel_size_for


def _points(name: str, points, device) -> wp.array:
    """A wp.vec3 array on ``device``: a Warp array as it is, else (N, 3) floats in float32."""
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3 or points.ndim != 1:
            raise ValueError(f"{name} must be a 1-d wp.vec3 array or (N, 3) floats, "
                             f"got {points.dtype} x {points.shape}")
        if points.device != device:
            raise ValueError(f"{name} is on {points.device}, the finder on {device}")
        return points
    p = _checks.array(name, points, shape=(None, 3), kind="float")
    return wp.array(np.ascontiguousarray(p, dtype=np.float32), dtype=wp.vec3, device=device)


def _indices(name: str, indices, n: int, device):
    """Optional subset of point indices as an int32 array on ``device`` (None: all)."""
    if indices is None:
        return None
    if isinstance(indices, wp.array):
        if indices.dtype != wp.int32 or indices.ndim != 1:
            raise ValueError(f"{name} must be a 1-d int32 array, got {indices.dtype} x {indices.shape}")
        return indices
    i = np.asarray(indices)
    if i.ndim != 1 or (len(i) and i.dtype.kind not in "iu"):
        raise ValueError(f"{name} must be a 1-d integer array, got {i.dtype} x {i.shape}")
    if len(i) and (i.min() < 0 or i.max() >= n):
        raise ValueError(f"{name} must index points 0..{n - 1}, got {i.min()}..{i.max()}")
    return wp.array(i.astype(np.int32), dtype=wp.int32, device=device)


class _Buffers:
    """Named device arrays that grow (by at least half) and never shrink."""

    def __init__(self, device):
        self.device = device
        self._arrays = {}

    def get(self, name: str, n: int, dtype=wp.int32) -> wp.array:
        """A view of ``n`` elements (contents undefined) of the buffer ``name``."""
        a = self._arrays.get(name)
        if a is None or a.shape[0] < n:
            size = max(n, 16) if a is None else max(n, a.shape[0] + a.shape[0] // 2)
            a = wp.empty(size, dtype=dtype, device=self.device)
            self._arrays[name] = a
        return a[:n]

    def identity(self, n: int) -> wp.array:
        """0, 1, ..., n-1 as int32."""
        a = self._arrays.get("identity")
        if a is None or a.shape[0] < n:
            a = wp.array(np.arange(max(n, 16), dtype=np.int32), dtype=wp.int32, device=self.device)
            self._arrays["identity"] = a
        return a[:n]

    @property
    def nbytes(self) -> int:
        return sum(a.capacity for a in self._arrays.values())


def _read_int(a: wp.array, i: int) -> int:
    return int(a[i:i + 1].numpy()[0])


def _grid_struct(dims, shift, v: float) -> grid_kernels.Grid:
    g = grid_kernels.Grid()
    g.dims = wp.vec3i(*dims)
    g.shift = wp.vec3i(*shift)
    g.voxel = v
    g.inv_voxel = 1.0 / v
    return g


def _sort_queries(buf: _Buffers, grid, bounds, num_voxels: int, positions, vertices, device):
    """The queries' counting sort into the grid (outside ones into the extra last
    cell): (order, cell_of, sorted positions), as ``VoxelDetector`` sorts B."""
    n = vertices.shape[0]
    counts = buf.get("q_counts", num_voxels + 1)
    offsets = buf.get("q_offsets", num_voxels + 1)
    cell_of, rank = buf.get("q_cell", n), buf.get("q_rank", n)
    order, sorted_positions = buf.get("q_order", n), buf.get("q_positions", n, wp.vec3)
    dummy, dummy3 = buf.get("dummy", 1), buf.get("dummy3", 1, wp.vec3)
    counts.zero_()
    wp.launch(grid_kernels.count_vertices, dim=n, device=device,
              inputs=[grid, bounds, positions, vertices, counts, cell_of, rank, num_voxels, dummy, -1, 0, dummy,
                      dummy, dummy3])
    wp.utils.array_scan(counts, offsets, inclusive=False)
    wp.launch(grid_kernels.scatter_order, dim=n, device=device,
              inputs=[positions, vertices, cell_of, rank, offsets], outputs=[order, sorted_positions])
    return order, cell_of, sorted_positions


class _Finder:
    def __init__(self, device, voxel_budget):
        self.device = wp.get_device(device)
        self.voxel_budget = None if voxel_budget is None else _checks.positive_int("voxel_budget", voxel_budget)
        self._buf = _Buffers(self.device)
        self.count = 0
        # The last call's grid: voxel size v [m], voxels per axis, the index of the
        # voxel whose lower corner is the anchor [m] (float32 centre of the box).
        self.voxel_size = None
        self.dims = None
        self.shift = None
        self.anchor = None

    def _keep_grid(self, box, v, dims, shift):
        self.voxel_size, self.dims, self.shift = v, dims, shift
        b = box.astype(np.float32)
        self.anchor = ((b[0] + b[1]) * np.float32(0.5)).astype(np.float64)
        return _grid_struct(dims, shift, v)

    def _budget(self, num_targets: int) -> int:
        if self.voxel_budget is not None:
            return self.voxel_budget
        return min(DEFAULT_VOXEL_BUDGET, max(4096, 8 * num_targets))

    def _first_slots(self, hits_name: str, n: int):
        """(hits view of n, first slots of n + 1): hits[n] is kept 0, so after the
        exclusive scan first[n] is the total."""
        hits = self._buf.get(hits_name, n + 1)
        hits[n:].zero_()
        return hits[:n], hits

    def _two_pass(self, kernel, args, num_queries: int) -> int:
        """Count pass, exclusive scan, write pass of ``kernel`` (``args`` then write,
        hits, first, pairs, distance) into exact slots; returns the total."""
        d, n = self.device, num_queries
        hits, padded = self._first_slots("hits", n)
        first = self._buf.get("first", n + 1)
        pairs, distance = self._buf.get("pairs", 1, wp.vec2i), self._buf.get("distance", 1, float)
        wp.launch(kernel, dim=n, device=d, inputs=args + [0, hits, first, pairs, distance])
        wp.utils.array_scan(padded, first, inclusive=False)
        total = _read_int(first, n)
        pairs, distance = self._result(total, False)
        if total:
            wp.launch(kernel, dim=n, device=d, inputs=args + [1, hits, first, pairs, distance])
        return total

    def _result(self, total: int, as_numpy: bool):
        pairs = self._buf.get("pairs", total, wp.vec2i)
        distance = self._buf.get("distance", total, float)
        self.count = total
        if not as_numpy:
            return pairs, distance
        if total == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
        return pairs.numpy().astype(np.int64).reshape(-1, 2), distance.numpy().astype(np.float64)


class ContactFinder(_Finder):
    """Contact pairs between two point sets, for repeated calls: the voxel grid and
    every buffer are kept and grown, never re-detected.

    radius: r [m]; voxel_size: v [m], default r in "radius" mode and
    2^ceil(log2 r) in "voxel" mode (the detector's); mode: "radius" finds
    every pair strictly closer than r, "voxel" pairs each B point whose voxel (of a
    grid anchored at the centre of A's box, the paper's x0) holds an A point with the
    nearest A point there (ties to the lower A index); voxel_budget: the most voxels
    the grid may take, default max(4096, 8 per target point), at most 2^24. In
    "radius" mode v is doubled until the grid fits (exact, since v >= r) and the grid
    is over B's points, A's query it (the answer is symmetric); in "voxel" mode the
    grid is A's, v defines the answer, and a grid over the budget is a ValueError.

    ``find`` returns rows (index in A, index in B) sorted by A then B, and their
    distances [m]: as device arrays (views valid until the next call) or numpy.
    """

    def __init__(self, radius, *, voxel_size=None, mode: str = "radius", voxel_budget=None, device=None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.radius = _checks.positive("radius", radius)
        if voxel_size is None:
            # "radius": any v >= r is complete and exact, and v = r reads 27 r^3 of
            # candidates per query where 2^ceil(log2 r) reads up to 8x that; "voxel":
            # v defines the answer, the detector's power of two.
            self.base_voxel = voxel_size_for(self.radius, power_of_two=(mode == "voxel"))
        else:
            self.base_voxel = _checks.positive("voxel_size", voxel_size)
            if mode == "radius" and self.base_voxel < self.radius:
                raise ValueError(f"voxel_size must be at least radius {self.radius:.6g} m in 'radius' mode, "
                                 f"got {voxel_size!r}")
        super().__init__(device, voxel_budget)

    def find(self, points_a, points_b, *, indices_a=None, indices_b=None, as_numpy: bool = False):
        """(pairs, distances) of ``points_a`` (N, 3) against ``points_b`` (M, 3) [m]
        (wp.vec3 arrays on the finder's device, or numpy, computed in float32).

        indices_a, indices_b: optional subsets (int indices) taking part, each in
        increasing order for sorted rows (rows follow the lists' order otherwise).
        Returns pairs: (K,) wp.vec2i or, with ``as_numpy``, int64 (K, 2) rows (index
        in A, index in B) sorted; distances: (K,) [m] |x_b - x_a|.
        """
        d, buf = self.device, self._buf
        pa = _points("points_a", points_a, d)
        pb = _points("points_b", points_b, d)
        ia = _indices("indices_a", indices_a, pa.shape[0], d)
        ib = _indices("indices_b", indices_b, pb.shape[0], d)
        ia = buf.identity(pa.shape[0]) if ia is None else ia
        ib = buf.identity(pb.shape[0]) if ib is None else ib
        if ia.shape[0] == 0 or ib.shape[0] == 0:
            return self._result(0, as_numpy)
        if self.mode == "radius":  # targets B in the grid, queries A: rows sorted by A by construction
            (pt, it), (pq, iq) = (pb, ib), (pa, ia)
        else:
            (pt, it), (pq, iq) = (pa, ia), (pb, ib)
        nt, nq = it.shape[0], iq.shape[0]

        bounds = buf.get("bounds", 2, wp.vec3)
        wp.launch(grid_kernels.reset_bounds, dim=1, inputs=[bounds], device=d)
        wp.launch(grid_kernels.accumulate_bounds, dim=nt, inputs=[pt, it, bounds], device=d)
        box = bounds.numpy()
        extent = box[1].astype(np.float64) - box[0].astype(np.float64)
        v, budget = self.base_voxel, self._budget(nt)
        dims, shift = grid_shape(extent, self.radius, v)
        if self.mode == "radius":
            while int(np.prod(np.asarray(dims, dtype=np.int64))) > budget:
                v *= 2.0
                dims, shift = grid_shape(extent, self.radius, v)
        nvox = check_budget(dims, v, budget, extent)
        grid = self._keep_grid(box, v, dims, shift)

        # The targets' counting sort, positions copied into voxel order.
        counts_t, offsets_t = buf.get("t_counts", nvox), buf.get("t_offsets", nvox)
        cell_t, rank_t = buf.get("t_cell", nt), buf.get("t_rank", nt)
        index_t, positions_t = buf.get("t_index", nt), buf.get("t_positions", nt, wp.vec3)
        dummy, dummy3 = buf.get("dummy", 1), buf.get("dummy3", 1, wp.vec3)
        counts_t.zero_()
        wp.launch(grid_kernels.count_vertices, dim=nt, device=d,
                  inputs=[grid, bounds, pt, it, counts_t, cell_t, rank_t, -1, dummy, -1, 0, dummy, dummy, dummy3])
        wp.utils.array_scan(counts_t, offsets_t, inclusive=False)
        wp.launch(grid_kernels.scatter_vertices, dim=nt, device=d,
                  inputs=[pt, it, cell_t, rank_t, offsets_t, 1], outputs=[index_t, positions_t])
        order, cell_q, sorted_q = _sort_queries(buf, grid, bounds, nvox, pq, iq, d)

        if self.mode == "radius":
            args = [grid, counts_t, offsets_t, index_t, positions_t, order, cell_q, sorted_q, iq, self.radius]
            return self._result(self._two_pass(pair_kernels.radius_pass, args, nq), as_numpy)

        hits, padded = self._first_slots("hits", nq)
        first = buf.get("first", nq + 1)
        nearest, nearest_d = buf.get("nearest", nq), buf.get("nearest_d", nq, float)
        wp.launch(pair_kernels.voxel_nearest, dim=nq, device=d,
                  inputs=[grid, bounds, counts_t, offsets_t, index_t, positions_t, order, sorted_q],
                  outputs=[nearest, nearest_d, hits])
        wp.utils.array_scan(padded, first, inclusive=False)
        total = _read_int(first, nq)
        pairs, distance = self._result(total, False)
        if total:
            keys, values = buf.get("keys", 2 * total), buf.get("values", 2 * total)
            wp.launch(pair_kernels.compact_nearest, dim=nq, inputs=[nearest, hits, first, keys, values], device=d)
            # stable: the B points of one A point stay in increasing order
            wp.utils.radix_sort_pairs(keys, values, total, 0, max(1, (pa.shape[0] - 1).bit_length()))
            wp.launch(pair_kernels.nearest_rows, dim=total, inputs=[keys, values, iq, nearest_d],
                      outputs=[pairs, distance], device=d)
        return self._result(total, as_numpy)


class TriangleContactFinder(_Finder):
    """Points against a triangle mesh within a band: rows (point, triangle) and the
    exact point-triangle distance, for repeated calls.

    band: b [m], a triangle is reported when its closest point is strictly nearer
    than b; voxel_size: v [m], default the mean largest side of the triangles' boxes
    grown by b (recomputed each call from the current positions, so a stretched mesh
    stays complete: the lists follow the boxes, whatever v); voxel_budget: as ``ContactFinder``'s, per
    triangle (v is doubled until the grid fits).
    """

    def __init__(self, band, *, voxel_size=None, voxel_budget=None, device=None):
        self.band = _checks.positive("band", band)
        self.base_voxel = None if voxel_size is None else _checks.positive("voxel_size", voxel_size)
        super().__init__(device, voxel_budget)

    def find(self, points, vertices, triangles, *, indices=None, as_numpy: bool = False):
        """(pairs, distances) of ``points`` (N, 3) [m] against the mesh of ``vertices``
        (V, 3) [m] and ``triangles`` (T, 3) vertex indices (Warp arrays on the
        finder's device or numpy; float32). indices: optional subset of the points,
        in increasing order for sorted rows. Returns pairs (K,) wp.vec2i or, with
        ``as_numpy``, int64 (K, 2) rows (point index, triangle index) sorted, and
        distances (K,) [m]."""
        d, buf = self.device, self._buf
        pq = _points("points", points, d)
        pv = _points("vertices", vertices, d)
        tris = triangles
        if not isinstance(tris, wp.array):
            t = _checks.array("triangles", triangles, shape=(None, 3), kind="int")
            if len(t) and (t.min() < 0 or t.max() >= pv.shape[0]):
                raise ValueError(f"triangles must index vertices 0..{pv.shape[0] - 1}, got {t.min()}..{t.max()}")
            tris = wp.array(t.astype(np.int32), dtype=wp.int32, device=d)
        elif tris.dtype != wp.int32 or tris.ndim != 2 or tris.shape[1] != 3:
            raise ValueError(f"triangles must be an int32 (T, 3) array, got {tris.dtype} x {tris.shape}")
        iq = _indices("indices", indices, pq.shape[0], d)
        iq = buf.identity(pq.shape[0]) if iq is None else iq
        nt, nq = tris.shape[0], iq.shape[0]
        if nt == 0 or nq == 0:
            return self._result(0, as_numpy)

        lower, upper = buf.get("box_lower", nt, wp.vec3), buf.get("box_upper", nt, wp.vec3)
        bounds, extent_sum = buf.get("bounds", 2, wp.vec3), buf.get("extent_sum", 1, float)
        wp.launch(grid_kernels.reset_bounds, dim=1, inputs=[bounds], device=d)
        extent_sum.zero_()
        wp.launch(tri_kernels.triangle_boxes, dim=nt, inputs=[pv, tris, self.band],
                  outputs=[lower, upper, bounds, extent_sum], device=d)
        box = bounds.numpy()
        extent = box[1].astype(np.float64) - box[0].astype(np.float64)
        # Any v is complete here (lists by box overlap): the mean side, not rounded up
        # to a power of two, which would put up to 4x the triangles of a surface in a voxel.
        v = self.base_voxel or max(float(extent_sum.numpy()[0]) / nt, 1e-3 * float(np.max(extent)))
        budget = self._budget(nt)
        dims, shift = grid_shape(extent, v, v)  # a voxel to spare around the boxes
        while int(np.prod(np.asarray(dims, dtype=np.int64))) > budget:
            v *= 2.0
            dims, shift = grid_shape(extent, v, v)
        nvox = int(np.prod(np.asarray(dims, dtype=np.int64)))
        grid = self._keep_grid(box, v, dims, shift)

        counts = buf.get("t_counts", nvox + 1)
        offsets = buf.get("t_offsets", nvox + 1)
        counts.zero_()
        wp.launch(tri_kernels.list_triangles, dim=nt, device=d,
                  inputs=[grid, bounds, lower, upper, 0, counts, offsets, buf.get("listed", 1)])
        wp.utils.array_scan(counts, offsets, inclusive=False)
        entries = _read_int(offsets, nvox)
        listed, cursor = buf.get("listed", entries), buf.get("cursor", nvox + 1)
        wp.copy(cursor, offsets)
        wp.launch(tri_kernels.list_triangles, dim=nt, device=d,
                  inputs=[grid, bounds, lower, upper, 1, counts, cursor, listed])
        order, cell_q, sorted_q = _sort_queries(buf, grid, bounds, nvox, pq, iq, d)

        args = [counts, offsets, listed, lower, upper, pv, tris, order, cell_q, sorted_q, iq, self.band, nvox]
        return self._result(self._two_pass(tri_kernels.band_pass, args, nq), as_numpy)
