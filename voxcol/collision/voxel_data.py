"""VoxelData: the dense voxel grid of one body pair and body A's vertices sorted into it."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import contact_query as query_kernels
from ..kernels import voxel_grid as grid_kernels


class VoxelData:
    """A dense grid fixed to body A, anchored at the centre x0 of A's bounding box.

    dims: voxels per axis (nx, ny, nz); shift: per axis the index of the voxel whose
    lower corner is x0 (n/2 for a full grid, less or more for a "half" grid), so
    formula (1) reads i = floor((x - x0)/v) + shift, valid for 0 <= i < n, cells
    half-open [lower, upper); voxel_size: v [m]; num_slots: how many A vertices the
    grid sorts (A's surface vertices).

    Device arrays: ``counts`` and ``offsets`` (int32 per voxel, the counting sort),
    ``sorted_index`` (int32 per slot, the A vertex index in voxel order),
    ``sorted_positions`` (vec3 per slot [m], when ``copy_positions``), ``cell_of``
    and ``rank`` (int32 per A vertex), ``bounds`` (vec3 [2]: A's box, lower and
    upper [m], whose centre is x0), ``dropped`` (int32 [1]: A vertex visits outside,
    summed over the rebuilds), ``escapes`` (int32 [1]: A vertices that left the grid
    in the last rebuild; a half grid's far half does not count), ``escapes_max``
    (int32 [1]: the most of any rebuild since the detector's last check) and
    ``box_max`` (vec3 [1]: the largest extent of A's box [m] per axis since then).
    """

    def __init__(self, dims, shift, voxel_size: float, num_slots: int, *, copy_positions: bool = True, device=None):
        self.dims = tuple(int(n) for n in dims)
        self.shift = tuple(int(s) for s in shift)
        self.voxel_size = float(voxel_size)
        self.num_voxels = int(np.prod(self.dims, dtype=np.int64))
        self.num_slots = int(num_slots)
        self.copy_positions = bool(copy_positions)
        self.device = wp.get_device(device)
        self.half_axis, self.half_sign = -1, 0  # set by the Initializer for a "half" grid
        # The box [m] (3,) the grid was sized for, what a regrowth starts from: the
        # Initializer sets it; a grid made by hand counts its whole size.
        self.extent = np.asarray(self.dims, dtype=np.float64) * self.voxel_size
        d = self.device
        g = grid_kernels.Grid()
        g.dims = wp.vec3i(*self.dims)
        g.shift = wp.vec3i(*self.shift)
        g.voxel = self.voxel_size
        g.inv_voxel = 1.0 / self.voxel_size
        self.grid = g
        self.counts = wp.zeros(self.num_voxels, dtype=wp.int32, device=d)
        self.offsets = wp.zeros(self.num_voxels, dtype=wp.int32, device=d)
        n = max(self.num_slots, 1)
        self.sorted_index = wp.zeros(n, dtype=wp.int32, device=d)
        self.sorted_positions = wp.zeros(n if self.copy_positions else 1, dtype=wp.vec3, device=d)
        self.cell_of = wp.zeros(n, dtype=wp.int32, device=d)
        self.rank = wp.zeros(n, dtype=wp.int32, device=d)
        self.bounds = wp.zeros(2, dtype=wp.vec3, device=d)
        self.dropped = wp.zeros(1, dtype=wp.int32, device=d)
        self.escapes = wp.zeros(1, dtype=wp.int32, device=d)
        self.escapes_max = wp.zeros(1, dtype=wp.int32, device=d)
        self.box_max = wp.zeros(1, dtype=wp.vec3, device=d)
        s = query_kernels.SortedA()
        s.counts = self.counts
        s.offsets = self.offsets
        s.index = self.sorted_index
        s.positions = self.sorted_positions
        s.copied = 1 if self.copy_positions else 0
        self.sorted = s

    # -- host views (each reads the device: not for use inside a step) -------------
    @property
    def anchor(self) -> np.ndarray:
        """x0 [m], the centre of A's bounding box at the last rebuild."""
        b = self.bounds.numpy().astype(np.float32)
        return ((b[0] + b[1]) * np.float32(0.5)).astype(np.float64)

    @property
    def origin(self) -> np.ndarray:
        """Lower corner [m] of voxel (0, 0, 0) at the last rebuild."""
        return self.anchor - np.asarray(self.shift, dtype=np.float64) * self.voxel_size

    @property
    def upper(self) -> np.ndarray:
        """Upper corner [m] of the grid (exclusive) at the last rebuild."""
        return self.origin + np.asarray(self.dims, dtype=np.float64) * self.voxel_size

    def voxel_indices(self, points) -> np.ndarray:
        """Formula (1) for ``points`` (N, 3) [m] at the current anchor: (N, 3) int,
        rows (-1, -1, -1) for points outside the grid."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        out = wp.empty(len(p), dtype=wp.vec3i, device=self.device)
        if len(p):
            wp.launch(grid_kernels.voxel_coords, dim=len(p), device=self.device,
                      inputs=[self.grid, self.bounds, wp.array(p, dtype=wp.vec3, device=self.device)],
                      outputs=[out])
        return out.numpy().astype(np.int64).reshape(-1, 3)

    def occupancy(self) -> np.ndarray:
        """A vertices per voxel, shape (nz, ny, nx) (x fastest, as stored)."""
        return self.counts.numpy().reshape(self.dims[::-1]).copy()

    def voxel_lists(self) -> dict[tuple[int, int, int], np.ndarray]:
        """{(i, j, k): A vertex indices in that voxel} for the occupied voxels."""
        counts = self.counts.numpy()
        offsets = self.offsets.numpy()
        index = self.sorted_index.numpy()
        nx, ny, _ = self.dims
        out = {}
        for c in np.flatnonzero(counts):
            key = (int(c % nx), int(c // nx % ny), int(c // (nx * ny)))
            out[key] = index[offsets[c]:offsets[c] + counts[c]].copy()
        return out

    @property
    def nbytes(self) -> int:
        """Device memory [bytes] held by the grid and the sort."""
        return 8 * self.num_voxels + 12 * self.num_slots + (12 * self.num_slots if self.copy_positions else 0)

    def __repr__(self) -> str:
        nx, ny, nz = self.dims
        return (f"VoxelData({nx}x{ny}x{nz} voxels of {self.voxel_size:.4g} m, shift {self.shift}, "
                f"{self.num_slots} A vertices, on {self.device})")
