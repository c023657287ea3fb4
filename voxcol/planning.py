"""Planning metrics: the figures a surgeon compares between implants, one set a frame.

A scene's *tissue* is each body that is body B of a collision (the soft side of the
pair: ``tissue`` in both bundled scenes); its *skin* is the part of its outer surface
that faces away from the chest wall. Definitions (columns of the metrics row):

``<tissue>.projection_change_m``
    The largest outward displacement of a skin vertex along the chest-wall normal n,
    max_i (x_i - x_i^rest)·n [m] (negative when the whole skin moved inward).
``<tissue>.displaced_volume_ml``
    The volume between the skin now and at rest, counted outward along n [ml]: with the
    skin a piecewise-linear height field over the chest-wall plane, the volume under it
    is Σ_tri A_n·h̄ (A_n the triangle's area projected on the plane, signed by its
    orientation; h̄ the mean of its corners' heights along n), exact for a plane
    triangle; the column is V_now - V_rest.
``<tissue>.max_skin_stretch``, ``…_at_x_m``, ``…_at_y_m``, ``…_at_z_m``
    The largest principal stretch λ₁ (current length over rest length along the most
    stretched direction, 1 = unstretched) over the skin's triangles, from each
    triangle's deformation gradient against its rest shape, and the rest position [m]
    of that triangle's centroid (where it is on the undeformed body).
``<pair>.peak_contact_pressure_Pa``, ``<pair>.p95_contact_pressure_Pa``, ``<pair>.mean_contact_pressure_Pa``, ``<pair>.contact_area_m2``
    On body B's surface vertices that carry contact force in the frame's last substep:
    the pressure of a vertex is |f_i|/a_i, a_i a third of the current area of its
    outer-surface triangles; the peak is the largest, the p95 the least pressure that
    95 % of the contact area carries at most (sorted by pressure, the first whose
    cumulative area reaches 0.95 Σa_i), the area Σa_i, the mean Σ|f_i|/Σa_i (the
    area-weighted mean pressure). 0 without contact.
Fill volume and pressure are the inflation driver's ``<fill>.volume_ml`` and
``<fill>.pressure_Pa`` (``voxcol.drivers.InflationDriver.metrics``).

The chest-wall normal n: the normal of the scene's first rigid wall (``[walls.*]``,
the chest wall of ``implant_inflate``) when it has one; otherwise the plane fitted to
the tissue's fixed vertices (least squares, the direction of least spread), oriented
from them toward the tissue's centroid (``cylinder_press``'s fixed bottom gives +z);
+z for a tissue with fewer than three fixed vertices. The skin: the triangles of the
tissue's outer surface with all corners in its ``top`` vertex set when it has one (a
slab; a pocket's wall is not skin even where it faces away from the wall), else the
outer-surface triangles whose rest normal has a positive component along n.
"""

from __future__ import annotations

import numpy as np

from .metrics import outer_triangles, vertex_areas

ML = 1e-6  # [m^3]


def principal_stretches(rest: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(T, 2) principal stretches (λ₁ ≥ λ₂) of T triangles, rest and current (T, 3, 3)
    corner positions [m]: the singular values of the in-plane deformation gradient."""
    rest, current = np.asarray(rest, dtype=np.float64), np.asarray(current, dtype=np.float64)
    a, b = rest[:, 1] - rest[:, 0], rest[:, 2] - rest[:, 0]
    e1 = a / np.linalg.norm(a, axis=1, keepdims=True)
    normal = np.cross(a, b)
    e2 = np.cross(normal / np.linalg.norm(normal, axis=1, keepdims=True), e1)
    # Rest edges in the triangle's own orthonormal frame (2x2), current edges in space (3x2).
    dm = np.stack([np.stack([(a * e1).sum(1), (a * e2).sum(1)], 1), np.stack([(b * e1).sum(1), (b * e2).sum(1)], 1)], 2)
    ds = np.stack([current[:, 1] - current[:, 0], current[:, 2] - current[:, 0]], 2)
    f = ds @ np.linalg.inv(dm)
    c = np.swapaxes(f, 1, 2) @ f
    eig = np.linalg.eigvalsh(c)  # ascending
    return np.sqrt(np.clip(eig[:, ::-1], 0.0, None))


def volume_under(points: np.ndarray, triangles: np.ndarray, normal: np.ndarray) -> float:
    """Σ_tri A_n·h̄ [m^3]: the volume between a surface given as a height field along
    ``normal`` and the plane through the origin normal to it (see the module's text)."""
    p = np.asarray(points, dtype=np.float64)[triangles]
    projected_area = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) @ normal
    return float((projected_area * (p @ normal).mean(axis=1)).sum())


def contact_pressure(forces: np.ndarray, areas: np.ndarray) -> tuple[float, float, float, float]:
    """(peak [Pa], 95th percentile by area [Pa], area-weighted mean [Pa], contact area
    [m^2]) over the vertices whose contact force (N, 3) [N] is nonzero, each carrying
    ``areas`` (N,) [m^2]. The percentile is the least pressure that 95 % of the contact
    area carries at most: unlike the peak, one vertex's spike on a lattice corner does
    not set it (planning_teardrop's peak grows 17–18 % a spacing step from a 3 mm tissue on; this moves 8 %)."""
    f = np.linalg.norm(np.asarray(forces, dtype=np.float64), axis=1)
    touching = (f > 0.0) & (areas > 0.0)
    if not touching.any():
        return 0.0, 0.0, 0.0, 0.0
    a = areas[touching]
    pressure = f[touching] / a
    area = float(a.sum())
    order = np.argsort(pressure, kind="stable")
    covered = np.cumsum(a[order])
    p95 = float(pressure[order][min(int(np.searchsorted(covered, 0.95 * covered[-1])), len(order) - 1)])
    return float(pressure.max()), p95, float(f[touching].sum() / area), area


def chest_wall_normal(world, tissue) -> np.ndarray:
    """The unit chest-wall normal for ``tissue`` (see the module's text for the rule)."""
    for wall in world.walls.values():
        n = np.asarray(wall.normal, dtype=np.float64).ravel()[:3]
        return n / np.linalg.norm(n)
    rest = tissue.rest_positions.numpy().astype(np.float64)
    fixed = rest[tissue.fixed_np]
    if len(fixed) < 3:
        return np.array([0.0, 0.0, 1.0])
    centre = fixed.mean(axis=0)
    n = np.linalg.svd(fixed - centre, full_matrices=False)[2][-1]
    return n if (rest.mean(axis=0) - centre) @ n >= 0.0 else -n


def skin_triangles(tissue, normal: np.ndarray) -> np.ndarray:
    """The tissue's skin triangles (see the module's text)."""
    tris = outer_triangles(tissue)
    top = tissue.vertex_sets.get("top")
    if top is not None and len(top):
        on_top = np.zeros(tissue.num_vertices, dtype=bool)
        on_top[top] = True
        return tris[np.all(on_top[tris], axis=1)]
    p = tissue.rest_positions.numpy().astype(np.float64)[tris]
    return tris[np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) @ normal > 0.0]


class PlanningMeter:
    """The planning columns of a world's metrics row (``row()``), once a frame."""

    def __init__(self, world):
        self.world = world
        self.tissues = {}
        for c in world.collisions.values():
            t = c.body_b
            if t.name in self.tissues:
                continue
            n = chest_wall_normal(world, t)
            skin = skin_triangles(t, n)
            rest = t.rest_positions.numpy().astype(np.float64)
            # The rest shape is read once: it never changes during a run.
            self.tissues[t.name] = (t, n, skin, np.unique(skin), rest, volume_under(rest, skin, n))
        self.outer = {c.body_b.name: outer_triangles(c.body_b) for c in world.collisions.values()}

    def row(self) -> dict:
        row = {}
        current = {}
        for name, (t, n, skin, skin_vertices, rest, rest_volume) in self.tissues.items():
            x = current[name] = t.positions.numpy().astype(np.float64)
            u = (x[skin_vertices] - rest[skin_vertices]) @ n
            row[f"{name}.projection_change_m"] = float(u.max()) if len(u) else 0.0
            row[f"{name}.displaced_volume_ml"] = (volume_under(x, skin, n) - rest_volume) / ML
            if len(skin):
                stretch = principal_stretches(rest[skin], x[skin])[:, 0]
                worst = int(np.argmax(stretch))
                # In world coordinates, as the user gave the scene (the arrays hold
                # offsets from the body's origin).
                where = rest[skin[worst]].mean(axis=0) + t.origin
                row[f"{name}.max_skin_stretch"] = float(stretch[worst])
            else:
                where = np.full(3, np.nan)
                row[f"{name}.max_skin_stretch"] = 1.0
            for axis, value in zip("xyz", where):
                row[f"{name}.max_skin_stretch_at_{axis}_m"] = float(value)
        for pair, c in self.world.collisions.items():
            b = c.body_b
            x = current.get(b.name)
            if x is None:
                x = b.positions.numpy().astype(np.float64)
            areas = vertex_areas(x, self.outer[b.name], b.num_vertices)
            peak, p95, mean, area = contact_pressure(c.contact_force_b.numpy(), areas)
            row[f"{pair}.peak_contact_pressure_Pa"] = peak
            row[f"{pair}.p95_contact_pressure_Pa"] = p95
            row[f"{pair}.mean_contact_pressure_Pa"] = mean
            row[f"{pair}.contact_area_m2"] = area
        return row


def _ending(rows: list[dict], suffix: str) -> list[str]:
    return [k[: -len(suffix)] for k in rows[0] if k.endswith(suffix)] if rows else []


def summary_lines(rows: list[dict]) -> list[str]:
    """The run summary's planning lines: per tissue the last frame's projection change
    and displaced volume and the largest skin stretch over the frames (and where); per
    pair the peak pressure over the frames and the last frame's mean pressure and area;
    per fill the last frame's volume and pressure."""
    if not rows:
        return []
    last = rows[-1]
    lines = []
    for t in _ending(rows, ".projection_change_m"):
        worst = max(rows, key=lambda r: r[f"{t}.max_skin_stretch"])
        at = ", ".join(f"{worst[f'{t}.max_skin_stretch_at_{a}_m'] * 1e3:.1f}" for a in "xyz")
        lines.append(f"  planning      {t}: projection change {last[f'{t}.projection_change_m'] * 1e3:.2f} mm, "
                     f"displaced volume {last[f'{t}.displaced_volume_ml']:.1f} ml (last frame); largest skin "
                     f"stretch {worst[f'{t}.max_skin_stretch']:.3f} at ({at}) mm rest, frame {worst['frame']}")
    for p in _ending(rows, ".peak_contact_pressure_Pa"):
        peak = max(r[f"{p}.peak_contact_pressure_Pa"] for r in rows)
        lines.append(f"                {p}: peak contact pressure {peak:.0f} Pa (over the frames); last frame mean "
                     f"{last[f'{p}.mean_contact_pressure_Pa']:.0f} Pa over {last[f'{p}.contact_area_m2'] * 1e4:.1f} cm^2, "
                     f"95 % of it under {last[f'{p}.p95_contact_pressure_Pa']:.0f} Pa")
    for f in _ending(rows, ".pressure_Pa"):
        if f"{f}.volume_ml" in last:
            lines.append(f"                {f}: fill {last[f'{f}.volume_ml']:.1f} ml at {last[f'{f}.pressure_Pa']:.0f} Pa "
                         "(last frame)")
    return lines
