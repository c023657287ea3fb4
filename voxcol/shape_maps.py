"""Maps of the square onto the disk and of the cube onto the ball, for curved lattices.

``voxcol.lattice`` sends structured grids through these maps so that the boundary
vertices of a cylinder or an ellipsoid lie exactly on the analytic surface. Each
map sends the square's edges (the cube's faces) onto the circle (the sphere); the
"concentric" maps keep every cell a sizeable fraction of a regular one, the smooth
"elliptical" maps collapse the cells at the square's corners (cube's edges).
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAPPINGS", "square_to_disk", "cube_to_ball"]

MAPPINGS = ("concentric", "elliptical")


def _check_mapping(name: str, mapping) -> str:
    if mapping not in MAPPINGS:
        raise ValueError(f"{name}: mapping must be one of {', '.join(MAPPINGS)}, got {mapping!r}")
    return mapping


def square_to_disk(u: np.ndarray, v: np.ndarray, mapping: str = "concentric") -> tuple[np.ndarray, np.ndarray]:
    """Map [-1, 1]^2 onto the unit disk, the square's edges onto the circle.

    "concentric" (Shirley-Chiu): concentric squares go to concentric circles at equal
    angle steps. It is equal-area, so every cell keeps the same area and the corner
    cells stay full-sized; it is only C0 across the diagonals.
    "elliptical": x = u sqrt(1 - v^2/2), y = v sqrt(1 - u^2/2). Smooth, but its
    Jacobian vanishes at the square's corners, so the corner cells shrink like 1/n.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if mapping == "elliptical":
        return u * np.sqrt(1.0 - 0.5 * v * v), v * np.sqrt(1.0 - 0.5 * u * u)
    u_major = np.abs(u) >= np.abs(v)
    major = np.where(u_major, u, v)
    minor = np.where(u_major, v, u)
    safe = np.where(major == 0.0, 1.0, major)
    phi = 0.25 * np.pi * minor / safe
    along, across = major * np.cos(phi), major * np.sin(phi)
    return np.where(u_major, along, across), np.where(u_major, across, along)


def _cube_surface_to_sphere(q: np.ndarray) -> np.ndarray:
    """x' = x sqrt(1 - y^2/2 - z^2/2 + y^2 z^2/3) and cyclic: on the cube's surface, onto the sphere."""
    q2 = q * q
    out = np.empty_like(q)
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        out[:, a] = q[:, a] * np.sqrt(1.0 - 0.5 * q2[:, b] - 0.5 * q2[:, c] + q2[:, b] * q2[:, c] / 3.0)
    return out


def cube_to_ball(p: np.ndarray, mapping: str = "concentric") -> np.ndarray:
    """Map points of [-1, 1]^3 (N, 3) onto the unit ball, the cube's faces onto the sphere.

    "elliptical": the formula of ``_cube_surface_to_sphere`` applied everywhere.
    Smooth, but its Jacobian vanishes along the cube's 12 edges and at its 8 corners,
    so the cells there collapse (corner cells like 1/n^2 of a regular cell).
    "concentric": each cube shell max|p_i| = r goes onto the sphere of radius r by that
    formula, so the map is the shell construction carried to the centre. Only C0
    across the cube's diagonal planes, but no cell collapses.
    Both send the cube's surface to the same points.
    """
    p = np.asarray(p, dtype=np.float64)
    if mapping == "elliptical":
        return _cube_surface_to_sphere(p)
    r = np.abs(p).max(axis=1, keepdims=True)
    s = _cube_surface_to_sphere(p / np.where(r == 0.0, 1.0, r))
    # The formula is exact on the cube's surface; normalising only removes rounding.
    norm = np.linalg.norm(s, axis=1, keepdims=True)
    return r * s / np.where(norm == 0.0, 1.0, norm)
