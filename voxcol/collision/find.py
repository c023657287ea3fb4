"""find_contacts and find_triangle_contacts: one-shot calls of the finders on numpy point sets."""

from __future__ import annotations

import numpy as np

from .. import _checks
from .finder import ContactFinder, TriangleContactFinder
from .initializer import MODES


def find_contacts(points_a, points_b, radius, *, voxel_size=None, roi=None, mode: str = "radius", device=None,
                  voxel_budget=None) -> np.ndarray:
    """Contact pairs between two point sets (a one-shot ``ContactFinder``).

    points_a, points_b: (N, 3), (M, 3) [m] (computed in float32, as on the bodies);
    radius: r [m]; voxel_size: v [m], default as ``ContactFinder``'s; roi: optional
    (lower, upper) [m] of an axis-aligned box, inclusive: only points inside it take
    part; mode: "radius" gives one row for every pair strictly closer than r (the
    grid is over B's points, which A's query: the answer does not depend on it);
    "voxel" one row per B point whose voxel holds an A point, paired with the nearest
    A point there (ties to the lower A index), in a grid anchored at the centre of
    the box of the A points taking part, the paper's x0.
    voxel_budget: the most voxels the grid may take, default max(4096, 8 per point of
    the grid's side) (at most 2^24). In "radius" mode the voxel size is doubled until
    the grid fits, which stays exact since v >= r; in "voxel" mode v defines the
    answer and a grid over the budget is a ValueError.

    Returns an int64 array (K, 2), rows (index in A, index in B), sorted by A then B
    (by construction: a count pass, a scan and a write pass into exact slots).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    pa = _checks.array("points_a", points_a, shape=(None, 3), kind="float")
    pb = _checks.array("points_b", points_b, shape=(None, 3), kind="float")
    r = _checks.positive("radius", radius)
    finder = ContactFinder(r, voxel_size=voxel_size, mode=mode, voxel_budget=voxel_budget, device=device)
    ia = np.arange(len(pa))
    ib = np.arange(len(pb))
    if roi is not None:
        try:
            lower, upper = roi
        except (TypeError, ValueError):
            raise ValueError(f"roi must be (lower, upper), two 3-vectors, got {roi!r}") from None
        lower = _checks.vector3("roi lower", lower)
        upper = _checks.vector3("roi upper", upper)
        if np.any(lower > upper):
            raise ValueError(f"roi lower must not exceed upper, got {lower.tolist()} and {upper.tolist()}")
        ia = ia[np.all((pa >= lower) & (pa <= upper), axis=1)]
        ib = ib[np.all((pb >= lower) & (pb <= upper), axis=1)]
    if len(ia) == 0 or len(ib) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs, _ = finder.find(pa, pb, indices_a=ia, indices_b=ib, as_numpy=True)
    return pairs


def find_triangle_contacts(points, vertices, triangles, band, *, voxel_size=None, voxel_budget=None,
                           device=None):
    """Points within ``band`` [m] of a triangle mesh: every (point, triangle) whose
    exact point-triangle distance is strictly below the band (``TriangleContactFinder``).

    points (N, 3) [m], vertices (V, 3) [m], triangles (T, 3) vertex indices.
    Returns (rows, distances): int64 (K, 2) rows (index in points, index in
    triangles) sorted, and float64 (K,) distances [m] (computed in float32).
    """
    band = _checks.positive("band", band)
    finder = TriangleContactFinder(band, voxel_size=voxel_size, voxel_budget=voxel_budget, device=device)
    return finder.find(points, vertices, triangles, as_numpy=True)
