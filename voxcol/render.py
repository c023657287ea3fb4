"""A picture of one frame of a run's USD, drawn headless (matplotlib's Agg backend).

Left: the deformed surfaces in 3D, cut away at the mid-plane (the half toward the
viewer left out, so an implant inside its pocket shows), each triangle coloured by the
frame's contact pressure [Pa] or displacement [mm] (the mean of its corners'
``contactPressure`` / ``displacementMagnitude`` primvars) on one colour scale for all
bodies (its top the 98th percentile of the nonzero values), with a colour bar and a little shading by the facet's normal. Right: the
section of every body's surface by that mid-plane (y = the middle of the bodies' box at
the frame), one outline colour per body: the view that shows a gap or a penetration at
a glance. Reads the USD only, so any finished (or interrupted) run can be drawn later.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

QUANTITIES = ("pressure", "displacement")
_OUTLINE_COLOURS = ("#c0392b", "#2c3e50", "#27ae60", "#8e44ad")


def read_frame(usd_path: str | Path, frame: int | None = None) -> tuple[int, dict]:
    """(frame, {body name: (points (S, 3) [m], triangles (T, 3), pressure (S,) [Pa],
    displacement (S,) [m])}) at ``frame`` of the USD (default: its last time sample)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd_path))
    scale = UsdGeom.GetStageMetersPerUnit(stage)
    bodies = {}
    last = None
    root = stage.GetDefaultPrim() if stage else None
    for prim in root.GetChildren() if root else []:
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        samples = mesh.GetPointsAttr().GetTimeSamples()
        last = int(samples[-1]) if samples else 0
        t = last if frame is None else frame
        if samples and t not in samples:
            raise ValueError(f"{usd_path}: no frame {t} (it has frames 0..{last})")
        pv = UsdGeom.PrimvarsAPI(prim)

        def values(name, default):
            v = pv.GetPrimvar(name).GetAttr().Get(t)
            return default if v is None else np.asarray(v, dtype=np.float64)

        points = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64) * scale
        tris = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 3)
        zeros = np.zeros(len(points))
        bodies[prim.GetName()] = (points, tris, values("contactPressure", zeros),
                                  values("displacementMagnitude", zeros) * scale)
    if not bodies:
        raise ValueError(f"{usd_path}: no body meshes")
    return (last if frame is None else frame), bodies


def section_segments(points: np.ndarray, triangles: np.ndarray, y0: float) -> np.ndarray:
    """(K, 2, 2) segments (x, z) [m] where the triangles cross the plane y = y0."""
    p = points[triangles]  # (T, 3, 3)
    s = p[:, :, 1] - y0
    segs = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        si, sj = s[:, i], s[:, j]
        cross = (si < 0) != (sj < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(cross, si / (si - sj), np.nan)
        pt = p[:, i] + w[:, None] * (p[:, j] - p[:, i])
        segs.append(np.where(cross[:, None], pt[:, [0, 2]], np.nan))
    ends = np.stack(segs, 1)  # (T, 3 edges, 2): each crossed triangle crosses two edges
    ok = np.isfinite(ends[:, :, 0])
    two = ok.sum(1) == 2
    e = ends[two][ok[two]].reshape(-1, 2, 2)
    return e


def render(usd_path: str | Path, out: str | Path, *, frame: int | None = None, color: str = "pressure",
           title: str = "") -> Path:
    """Draw ``frame`` (default: the last) of the run in ``usd_path`` to the PNG ``out``."""
    if color not in QUANTITIES:
        raise ValueError(f"color must be one of {QUANTITIES}, got {color!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    frame, bodies = read_frame(usd_path, frame)
    allpts = np.concatenate([b[0] for b in bodies.values()])
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    y0 = 0.5 * (lo[1] + hi[1])
    scale = 1.0 if color == "pressure" else 1e3  # [Pa] or [mm]
    # The top of the scale: the 98th percentile of the nonzero values, so that one
    # vertex's penalty spike does not wash out the rest (the colour bar marks the clip).
    values = np.concatenate([b[2] if color == "pressure" else b[3] for b in bodies.values()]) * scale
    nonzero = values[values > 0.0]
    vmax = max(float(np.percentile(nonzero, 98.0)) if len(nonzero) else 0.0, 1e-12)
    cmap = plt.get_cmap("YlOrRd" if color == "pressure" else "viridis")  # light at 0: unloaded surfaces stay visible
    norm = matplotlib.colors.Normalize(0.0, vmax)
    light = np.array([0.3, -0.6, 0.75])
    light /= np.linalg.norm(light)

    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    polys, faces, edges = [], [], []
    for k, (name, (pts, tris, pressure, disp)) in enumerate(bodies.items()):
        keep = tris[pts[tris][:, :, 1].mean(axis=1) >= y0]  # the far half: the cut shows the inside
        if not len(keep):
            continue
        value = (pressure if color == "pressure" else disp)[keep].mean(axis=1) * scale
        p = pts[keep] * 1e3
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        rgba = cmap(norm(value))
        rgba[:, :3] *= (0.55 + 0.45 * np.abs(n @ light))[:, None]
        polys.append(p)
        faces.append(rgba)
        # Thin edges in the body's outline colour tell the bodies apart where both are unloaded.
        edges.append(np.tile(matplotlib.colors.to_rgba(_OUTLINE_COLOURS[k % len(_OUTLINE_COLOURS)], 0.25), (len(p), 1)))
    if polys:  # one collection, so matplotlib orders the facets of all bodies together by depth
        ax3.add_collection3d(Poly3DCollection(np.concatenate(polys), facecolors=np.concatenate(faces),
                                              edgecolors=np.concatenate(edges), linewidths=0.3))
    span = (hi - lo).max() * 1e3
    mid = 0.5 * (lo + hi) * 1e3
    for setter, c in zip((ax3.set_xlim, ax3.set_ylim, ax3.set_zlim), mid):
        setter(c - span / 2, c + span / 2)
    ax3.set_box_aspect((1, 1, 1))
    ax3.view_init(elev=22, azim=-62)
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    ax3.set_title(f"frame {frame}, cut at y = {y0 * 1e3:.1f} mm")
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(mappable, ax=ax3, shrink=0.7, pad=0.1, extend="max" if values.max() > vmax else "neither",
                 label="contact pressure [Pa]" if color == "pressure" else "displacement [mm]")

    ax2 = fig.add_subplot(1, 2, 2)
    for k, (name, (pts, tris, _, _)) in enumerate(bodies.items()):
        segs = section_segments(pts, tris, y0) * 1e3
        ax2.add_collection(LineCollection(segs, colors=_OUTLINE_COLOURS[k % len(_OUTLINE_COLOURS)], linewidths=1.4,
                                          label=name))
    pad = 0.04 * span
    ax2.set_xlim(lo[0] * 1e3 - pad, hi[0] * 1e3 + pad)
    ax2.set_ylim(lo[2] * 1e3 - pad, hi[2] * 1e3 + pad)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x [mm]")
    ax2.set_ylabel("z [mm]")
    ax2.set_title(f"section y = {y0 * 1e3:.1f} mm")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
