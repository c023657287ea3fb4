"""The radius the vertex rules need, from body A's measured surface faces.

The vertex rules ("line", "plane3", "normal") only see a B vertex through A's
*vertices* within the radius r, so the worst place for a B vertex is the middle of
one of A's surface faces, the point farthest from every corner. Let

    rho_f = max over the corners k of |c_f - x_k|,   c_f the mean of face f's corners,

and rho = max_f rho_f, measured on the body's current positions (a mapped or
stretched lattice has faces larger than the nominal spacing h: the sphere mapping
of an expander's shell puts some face centres at 1.6 h from a corner). Then

* "plane3", "normal": r >= rho. A B vertex at any face centre then has every corner
  of that face as a partner, and these rules push along A's normal by the depth
  below A's tangent plane, so the vertex is held at the face (at full force where
  rho <= 0.75 r, the end of the detection taper, linearly less up to r).
* "line": r >= sqrt(2) rho, i.e. the face's size: on a square face of side h,
  rho = h/sqrt(2) and the bound is h. This rule pushes along the lines to the
  corners, which lie in the face plane when the B vertex reaches the face centre:
  there it has no normal force left. With r >= sqrt(2) rho the contact starts at a
  height sqrt(r^2 - rho^2) >= rho above the face centre, where the lines to the
  corners are at least 45 degrees from the face, and the overlap at the face plane
  is at least (sqrt(2) - 1) rho; with r just over rho (r = 0.72 h on a regular
  lattice passes r > h/sqrt(2)) the contact begins 0.14 h above the face with an
  overlap of 0.013 h and a block falls straight through.

The faces are the body's boundary quads when its triangles are split hexahedral
faces (``Body.from_hex_mesh`` stores quad q as triangles q and Q + q), else its
triangles. "voxel" mode pairs by shared voxels, not by distance, and other rules
(a surface rule testing A's triangles) need no such bound.
"""

from __future__ import annotations

import math

import numpy as np

# r >= factor * rho per vertex rule (see the module docstring).
RULE_FACTORS = {"line": math.sqrt(2.0), "plane3": 1.0, "normal": 1.0}
# Positions are float32: a nominal face's rho is measured within ~1e-7 relative, so
# r = h on a regular lattice must not be refused for the last bit.
RELATIVE_SLACK = 1.0e-6


def surface_faces(body) -> np.ndarray:
    """Body A's surface faces as corner lists: (Q, 4) quads when its triangles are
    split hexahedral faces (triangle q = (c0, c1, c2), triangle Q + q = (c0, c2, c3)),
    else its triangles (T, 3)."""
    tris = np.asarray(body.surface_triangles_np, dtype=np.int64)
    q = len(tris) // 2
    if len(tris) and len(tris) == 2 * q:
        first, second = tris[:q], tris[q:]
        if np.array_equal(first[:, 0], second[:, 0]) and np.array_equal(first[:, 2], second[:, 1]):
            return np.concatenate([first, second[:, 2:]], axis=1)
    return tris


def face_reach(points, faces) -> np.ndarray:
    """rho_f [m] per face: the largest distance from its centre (the mean of its
    corners) to a corner; ``points`` (N, 3) [m], ``faces`` (F, 3 or 4) indices."""
    corners = np.asarray(points, dtype=np.float64)[np.asarray(faces)]
    centre = corners.mean(axis=1, keepdims=True)
    return np.linalg.norm(corners - centre, axis=2).max(axis=1)


def largest_face_reach(body, positions=None) -> float:
    """rho [m]: the largest ``face_reach`` of body's surface faces at ``positions``
    (default its current positions), 0 for a body without faces."""
    faces = surface_faces(body)
    if len(faces) == 0:
        return 0.0
    x = body.positions_np() if positions is None else positions
    return float(face_reach(x, faces).max())


def radius_bound(eliminator: str, body_a, mode: str = "radius"):
    """(bound [m], rho [m]) that radius r must reach for ``eliminator`` on body A, or
    None when the rule or the mode has no such bound."""
    factor = RULE_FACTORS.get(eliminator)
    if factor is None or mode != "radius":
        return None
    rho = largest_face_reach(body_a)
    return factor * rho, rho


def check_radius(radius: float, eliminator: str, body_a, mode: str = "radius") -> None:
    """ValueError naming the radius, A's measured face size and the bound when
    ``radius`` [m] is below what ``eliminator`` needs on ``body_a`` (see module)."""
    b = radius_bound(eliminator, body_a, mode)
    if b is None:
        return
    bound, rho = b
    if radius < bound * (1.0 - RELATIVE_SLACK):
        how = "sqrt(2) times that: the face's size" if eliminator == "line" else "that distance"
        raise ValueError(
            f"radius {radius:.6g} m is too small for the {eliminator!r} rule on body A {body_a.name!r}: its largest "
            f"surface face has its centre {rho:.6g} m from a corner (measured; nominal spacing "
            f"{body_a.spacing:.6g} m), and {eliminator!r} needs r >= {how}, {bound:.6g} m, or B's vertices slip through A's faces")


def triangle_reach(body, positions=None) -> float:
    """The largest min(circumradius, 2/3 of the longest edge) [m] over ``body``'s
    surface triangles: how far a point of a triangle can be from its nearest corner
    (``kernels.surface.accumulate_reach``, here on the host)."""
    x = (body.positions.numpy() if positions is None else np.asarray(positions)).astype(np.float64)
    tris = body.surface_triangles_np
    if len(tris) == 0:
        return 0.0
    p = x[tris]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    reach = (2.0 / 3.0) * np.maximum(la, np.maximum(lb, lc))
    area2 = np.linalg.norm(np.cross(a, c), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = np.where(area2 > 0.0, la * lb * lc / (2.0 * np.where(area2 > 0, area2, 1.0)), np.inf)
    return float(np.minimum(reach, circum).max())


def check_surface_radius(radius: float, band: float, body_b) -> None:
    """ValueError unless the grid's radius covers the surface rule's search: A's grid
    spans A's box plus r, and B's triangles are reached through their corners, so a
    corner up to ``band`` [m] (thickness plus margin) plus B's triangle reach from A
    must still lie in the grid, or A's vertices miss B's triangles unseen."""
    need = band + triangle_reach(body_b)
    if radius < need * (1.0 - RELATIVE_SLACK):
        raise ValueError(
            f"radius {radius:.6g} m is too small for the 'surface' rule: the grid must reach the search band "
            f"{band:.6g} m (thickness plus margin) plus body B {body_b.name!r}'s largest triangle reach "
            f"{need - band:.6g} m (measured), {need:.6g} m, or contacts are missed; take radius >= {need:.4g} m")
