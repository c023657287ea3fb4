"""Initializer: sizes and builds the VoxelData of exactly two bodies."""

from __future__ import annotations

import math

import numpy as np

from .. import _checks
from .voxel_data import VoxelData

DEFAULT_VOXEL_BUDGET = 1 << 24  # voxels; 2 int32 per voxel = 128 MiB at the limit
# A grid regrown after A left it covers A's largest box in that frame times this: a
# body that keeps growing (an overfilled expander) then regrows every few frames, each
# regrowth one recomputed frame, and the voxels per axis grow by at least a quarter.
GROW_SLACK = 1.25
MODES = ("radius", "voxel")


def voxel_size_for(radius: float, power_of_two: bool = True) -> float:
    """The voxel size v [m] for contact radius ``radius`` [m]: 2^ceil(log2 r), or r.

    frexp is exact, so a radius that already is a power of two is kept as it is
    and the result is never below r (which makes the 27-voxel search complete).
    """
    r = _checks.positive("radius", radius)
    if not power_of_two:
        return r
    m, e = math.frexp(r)  # r = m * 2**e, 0.5 <= m < 1
    return r if m == 0.5 else math.ldexp(1.0, e)


def grid_shape(extent, margin: float, voxel: float, half_axis: int = -1, half_sign: int = 0):
    """(dims, shift) of a grid covering a box of ``extent`` (3,) [m] centred on x0,
    grown by ``margin`` [m] on every side; with ``half_axis`` >= 0 only the half on
    the ``half_sign`` side of x0 (plus the margin on the other).

    A side of length L needs floor(L/v) + 1 voxels: one more than ceil when L is a
    whole number of voxels, so a point exactly on the far face is still inside.
    """
    e = np.asarray(extent, dtype=np.float64)
    dims, shift = [], []
    for axis in range(3):
        far = int(math.floor((0.5 * e[axis] + margin) / voxel)) + 1
        near = int(math.floor(margin / voxel)) + 1
        if axis == half_axis:
            lo, hi = (near, far) if half_sign > 0 else (far, near)
        else:
            lo, hi = far, far
        dims.append(lo + hi)
        shift.append(lo)
    return tuple(dims), tuple(shift)


def check_budget(dims, voxel: float, voxel_budget: int, extent=None):
    """ValueError, giving the sizes, when ``dims`` holds more voxels than the budget."""
    n = int(np.prod(np.asarray(dims, dtype=np.int64)))
    if n > voxel_budget:
        where = "" if extent is None else f" over an extent of {np.round(np.asarray(extent, float), 6).tolist()} m"
        raise ValueError(
            f"voxel grid of {dims[0]} x {dims[1]} x {dims[2]} = {n} voxels (voxel size {voxel:.6g} m{where}) "
            f"exceeds voxel_budget={voxel_budget}, about {8 * n / 2**20:.1f} MiB; "
            f"raise voxel_budget, use a larger voxel_size or radius, or half=True")
    return n


class Initializer:
    """Builds the VoxelData of a pair (A, B): fixed to A, covering A's box plus a margin.

    radius: contact radius r [m] (also the margin the grid adds around A's box);
    voxel_size: v [m], default r; with ``power_of_two`` rounded up to 2^ceil(log2 v);
        in "radius" mode it may not be below r;
    half: cover only the half of A's box that faces B (the paper's "half" option):
        the side is fixed at build time by the direction from A's centre to B's,
        along the axis where they are farthest apart;
    growth: factor [-] >= 1 on A's current box, for a body that grows in the run
        (an inflating implant); extent: the largest box A reaches [m], a number or
        a 3-vector, in place of growth;
    voxel_budget: the most voxels a grid may have (ValueError above, with sizes);
    copy_positions: also keep A's positions in voxel order for the query.
    """

    def __init__(self, radius, *, voxel_size=None, power_of_two: bool = True, half: bool = False,
                 growth=1.0, extent=None, voxel_budget=DEFAULT_VOXEL_BUDGET, mode: str = "radius",
                 copy_positions: bool = True):
        self.radius = _checks.positive("radius", radius)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        if not isinstance(power_of_two, bool):
            raise ValueError(f"power_of_two must be True or False, got {power_of_two!r}")
        if not isinstance(half, bool):
            raise ValueError(f"half must be True or False, got {half!r}")
        base = self.radius if voxel_size is None else _checks.positive("voxel_size", voxel_size)
        v = voxel_size_for(base, power_of_two)
        if mode == "radius" and v < self.radius:
            raise ValueError(
                f"voxel_size must be at least the radius {self.radius:.6g} m in 'radius' mode "
                f"(the 27-voxel search would miss pairs), got {voxel_size!r}")
        self.voxel_size = v
        self.power_of_two = power_of_two
        self.half = half
        self.growth = _checks.positive("growth", growth)
        if self.growth < 1.0:
            raise ValueError(f"growth must be >= 1 (a factor on A's box), got {growth!r}")
        if extent is None:
            self.extent = None
        else:
            e = np.asarray(extent, dtype=np.float64)
            e = np.full(3, float(e)) if e.ndim == 0 else e
            e = _checks.vector3("extent", e)
            if np.any(e < 0.0):
                raise ValueError(f"extent must be non-negative, got {extent!r}")
            self.extent = e
        self.voxel_budget = _checks.positive_int("voxel_budget", voxel_budget)
        self.copy_positions = bool(copy_positions)

    def build(self, body_a, body_b) -> VoxelData:
        """The VoxelData for A's surface vertices, anchored at A's current box centre."""
        if body_a is body_b:
            raise ValueError(f"body_a and body_b must be two different bodies, got {body_a.name!r} twice")
        xa = body_a.positions_np()[body_a.surface_vertices_np]
        xb = body_b.positions_np()[body_b.surface_vertices_np]
        if len(xa) == 0:
            raise ValueError(f"body_a {body_a.name!r} has no surface vertices")
        lo, hi = xa.min(axis=0), xa.max(axis=0)
        extent = self.extent if self.extent is not None else (hi - lo) * self.growth
        axis, sign = -1, 0
        if self.half:
            if len(xb) == 0:
                raise ValueError(f"half=True needs surface vertices on body_b {body_b.name!r}")
            lo_b, hi_b = xb.min(axis=0), xb.max(axis=0)
            towards = 0.5 * (lo_b + hi_b) - 0.5 * (lo + hi)
            axis = int(np.argmax(np.abs(towards)))
            if towards[axis] == 0.0:
                raise ValueError("half=True needs body_b's box centre apart from body_a's, got the same centre")
            sign = 1 if towards[axis] > 0.0 else -1
        return self._grid(extent, axis, sign, len(xa), body_a.device)

    def regrow(self, data: VoxelData, box) -> VoxelData:
        """A larger grid after A left ``data``: per axis the larger of the extent it was
        sized for and ``GROW_SLACK`` times A's largest box ``box`` [m] (3,) seen since;
        the same voxel size and half side. ValueError over the voxel budget."""
        box = _checks.vector3("box", box)
        extent = np.maximum(data.extent, GROW_SLACK * box)
        dims, _ = grid_shape(extent, self.radius, self.voxel_size, data.half_axis, data.half_sign)
        while dims == data.dims:
            # A vertex out means A's box passed the extent by more than the margin, so
            # the slack alone adds a voxel; this only guards that argument.
            extent = extent * GROW_SLACK
            dims, _ = grid_shape(extent, self.radius, self.voxel_size, data.half_axis, data.half_sign)
        return self._grid(extent, data.half_axis, data.half_sign, data.num_slots, data.device)

    def _grid(self, extent, axis: int, sign: int, num_slots: int, device) -> VoxelData:
        dims, shift = grid_shape(extent, self.radius, self.voxel_size, axis, sign)
        check_budget(dims, self.voxel_size, self.voxel_budget, extent)
        data = VoxelData(dims, shift, self.voxel_size, num_slots, copy_positions=self.copy_positions, device=device)
        data.half_axis, data.half_sign = axis, sign
        data.extent = np.asarray(extent, dtype=np.float64).copy()
        return data
