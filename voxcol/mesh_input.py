"""Closed triangle surfaces from the user's files: STL, OBJ, PLY (trimesh) and USD (pxr).

``read_surface`` gives a ``Surface`` in metres, z up, after the scene's transform;
``surface_from_arrays`` does the same for vertices and triangles from Python. Both
check what a lattice needs (``check_closed``, ``check_size``) and raise ``MeshError``
(a ValueError) with one line naming the file and the problem.

Order of the transform: the file's units to metres, its up axis to z, then ``scale``,
``rotate_deg`` (about x, then y, then z, fixed axes, degrees), then ``translate`` [m].
USD files carry their own units and up axis (``metersPerUnit``, ``upAxis``), used
unless the scene names others; the other formats carry none (metres and z up unless
the scene says so).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Surface", "MeshError", "read_surface", "surface_from_arrays", "transform_points", "UNITS",
           "MESH_FORMATS", "edge_counts", "SIZE_LIMITS_M"]

UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 1.0e-3, "um": 1.0e-6, "in": 0.0254}
TRIMESH_FORMATS = (".stl", ".obj", ".ply")
USD_FORMATS = (".usd", ".usda", ".usdc")
MESH_FORMATS = TRIMESH_FORMATS + USD_FORMATS
# A body of a few millimetres to a torso: anything outside is almost surely a unit slip
# (a millimetre mesh read as metres is 1000x too large).
SIZE_LIMITS_M = (2.0e-3, 2.0)


class MeshError(ValueError):
    """A mesh that cannot become a body: ``where`` (file or label) and the problem."""

    def __init__(self, where: str, problem: str):
        self.where, self.problem = where, problem
        super().__init__(f"{where}: {problem}")


@dataclass
class Surface:
    """A closed, outward-oriented triangle surface in scene coordinates.

    vertices: (V, 3) float64 [m]; triangles: (T, 3) int64, counter-clockwise seen from
    outside; source: the file (or label) it came from; repaired: holes filled on request.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    source: str = "arrays"
    repaired: int = 0  # boundary edges before a requested repair closed them

    @property
    def volume(self) -> float:
        """Enclosed volume [m^3] by the divergence theorem, about the box centre
        (so float64 rounding does not grow with the distance from the origin)."""
        p = self.vertices - 0.5 * (self.vertices.min(axis=0) + self.vertices.max(axis=0))
        t = p[self.triangles]
        return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)

    @property
    def extent(self) -> np.ndarray:
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)


def _rotation(rotate_deg) -> np.ndarray:
    """Rotation matrix of angles [deg] about the fixed x, y then z axes."""
    ax, ay, az = np.radians(np.asarray(rotate_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


# y up -> z up is +90 degrees about x: (x, y, z) -> (x, -z, y), keeping the handedness.
_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def transform_points(points, *, meters_per_unit=1.0, up_axis="Z", scale=1.0, rotate_deg=(0.0, 0.0, 0.0),
                     translate=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Points (N, 3) in file units -> scene metres, by the order in the module docstring."""
    x = np.asarray(points, dtype=np.float64) * float(meters_per_unit)
    if str(up_axis).upper() == "Y":
        x = x @ _Y_TO_Z.T
    x = x * float(scale)
    return x @ _rotation(rotate_deg).T + np.asarray(translate, dtype=np.float64)


def _read_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on a malformed file
        raise MeshError(str(path), f"cannot read as {path.suffix[1:].upper()}: {e}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(str(path), "holds no triangle mesh")
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)


def _read_usd(path: Path) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Every Mesh prim of the stage in world space (polygons fanned into triangles),
    with the stage's metersPerUnit and upAxis."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise MeshError(str(path), "cannot open as USD")
    verts, tris, base = [], [], 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        pts = mesh.GetPointsAttr().Get()
        counts = mesh.GetFaceVertexCountsAttr().Get()
        index = mesh.GetFaceVertexIndicesAttr().Get()
        if pts is None or counts is None or index is None or len(pts) == 0:
            continue
        p = np.asarray(pts, dtype=np.float64)
        m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64)
        p = p @ m[:3, :3] + m[3, :3]  # USD matrices act on row vectors
        counts = np.asarray(counts, dtype=np.int64)
        index = np.asarray(index, dtype=np.int64)
        if np.any(counts < 3) or counts.sum() != len(index) or index.min() < 0 or index.max() >= len(p):
            raise MeshError(str(path), f"mesh {prim.GetPath()} has inconsistent faceVertexCounts/Indices")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        fan = []
        for j in range(1, int(counts.max()) - 1):  # polygon (s, s+1, ..., s+k-1) -> (s, s+j, s+j+1)
            s = starts[counts >= j + 2]
            fan.append(np.stack([index[s], index[s + j], index[s + j + 1]], axis=1))
        t = np.concatenate(fan)
        if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
            t = t[:, ::-1]
        verts.append(p)
        tris.append(t + base)
        base += len(p)
    if not verts:
        raise MeshError(str(path), "holds no Mesh prim with points and faces (empty mesh)")
    return (np.concatenate(verts), np.concatenate(tris), float(UsdGeom.GetStageMetersPerUnit(stage)),
            str(UsdGeom.GetStageUpAxis(stage)))


def edge_counts(triangles: np.ndarray) -> tuple[int, int]:
    """(boundary edges: used by one triangle, non-manifold edges: used by three or more)."""
    e = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, count = np.unique(e[:, 0] * (int(e.max()) + 1) + e[:, 1], return_counts=True)
    return int((count == 1).sum()), int((count > 2).sum())


def _merge(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coincident vertices merged (STL stores each triangle's corners apart), unused and
    degenerate (two equal corners) triangles dropped."""
    # Keyed from the box's corner at 1e-9 of its size, not of the largest coordinate: the
    # order np.unique gives is then the same wherever the mesh sits (a 50 mm ball moved by
    # 1 m listed 17 of its 114 vertices in another order, and the USD's imported mesh with them).
    lo = vertices.min(axis=0)
    scale = float((vertices.max(axis=0) - lo).max()) or 1.0
    key = np.round((vertices - lo) / (scale * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    t = inverse[triangles]
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
    used, t = np.unique(t, return_inverse=True)
    return vertices[first][used], t.reshape(-1, 3)


def _fill_holes(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each boundary loop closed by a fan round its centroid (trimesh's fill_holes needs
    networkx, which we do not otherwise need)."""
    e = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(e, axis=1)
    n = len(vertices)
    _, inverse, count = np.unique(key[:, 0] * n + key[:, 1], return_inverse=True, return_counts=True)
    open_edges = e[count[inverse.ravel()] == 1]  # directed as their one triangle has them
    following = {int(a): int(b) for a, b in open_edges}
    v, t = [vertices], [triangles]
    base = n
    while following:
        start = next(iter(following))
        loop, a = [], start
        while a in following:
            loop.append(a)
            a = following.pop(a)
        if len(loop) < 3:
            continue
        v.append(vertices[loop].mean(axis=0, keepdims=True))
        ring = np.array(loop)
        # The triangle beside the hole runs a -> b; the fill runs b -> a.
        t.append(np.stack([np.roll(ring, -1), ring, np.full(len(ring), base)], axis=1))
        base += 1
    return np.concatenate(v), np.concatenate(t)


def _finish(where: str, vertices, triangles, *, repair: bool, check_size_units: str | None = None) -> Surface:
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
        raise MeshError(where, f"vertices must be (V, 3) and triangles (T, 3), got {v.shape} and {t.shape}")
    if len(v) == 0 or len(t) == 0:
        raise MeshError(where, f"empty mesh ({len(v)} vertices, {len(t)} triangles)")
    if t.dtype.kind not in "iu" or t.min() < 0 or t.max() >= len(v):
        raise MeshError(where, f"triangles must index the {len(v)} vertices")
    if not np.all(np.isfinite(v)):
        raise MeshError(where, "vertices are not all finite")
    v, t = _merge(v, t.astype(np.int64))
    if len(t) == 0:
        raise MeshError(where, "empty mesh (every triangle is degenerate)")
    boundary, non_manifold = edge_counts(t)
    if non_manifold:
        raise MeshError(where, f"{non_manifold} non-manifold edges (shared by three or more triangles): "
                               "not the boundary of a solid")
    repaired = 0
    if boundary:
        if not repair:
            raise MeshError(where, f"open surface: {boundary} boundary edges (set repair = true to close small holes)")
        v, t = _fill_holes(v, t)
        repaired = boundary
        # What fill_holes cannot close, the winding number still classifies (it is
        # robust to small holes): a repaired surface is accepted with what remains.
    surface = Surface(v, t, where, repaired)
    vol = surface.volume
    if vol < 0.0:  # consistently inward: flip, rather than refuse a mesh a tool wrote inside out
        surface.triangles = surface.triangles[:, ::-1].copy()
    elif vol == 0.0:
        raise MeshError(where, "encloses no volume")
    return surface


def check_size(surface: Surface, units_note: str = "") -> None:
    """MeshError when the surface's largest extent is outside ``SIZE_LIMITS_M``."""
    size = surface.extent
    lo, hi = SIZE_LIMITS_M
    if not lo <= float(size.max()) <= hi:
        dims = " x ".join(f"{s:.4g}" for s in size)
        raise MeshError(surface.source, f"implausible size for a body: {dims} m{units_note} (expected its largest "
                                        f"extent between {lo * 1e3:g} mm and {hi:g} m: are the units right?)")


def read_surface(path, *, units: str = "auto", up_axis: str = "auto", scale: float = 1.0,
                 rotate_deg=(0.0, 0.0, 0.0), translate=(0.0, 0.0, 0.0), repair: bool = False) -> Surface:
    """The closed surface in the file at ``path``, transformed into scene metres.

    units: "auto" (USD: its metersPerUnit; others: m) or a key of ``UNITS``;
    up_axis: "auto" (USD: its upAxis; others: Z), "Y" or "Z";
    scale [-], rotate_deg [deg], translate [m]: see the module docstring;
    repair: try to close holes (trimesh) instead of refusing an open surface.
    MeshError naming the file on anything a body cannot be built from.
    """
    path = Path(path)
    where = str(path)
    if not path.exists():
        raise MeshError(where, "file not found")
    if not path.is_file():
        raise MeshError(where, "is not a file")
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise MeshError(where, f"unknown mesh format {path.suffix or '(no extension)'!r} "
                               f"(known: {', '.join(MESH_FORMATS)})")
    try:
        with open(path, "rb") as f:
            head = f.read(1)
    except OSError as e:
        raise MeshError(where, f"cannot read the file: {e.strerror or e}") from None
    if not head:
        raise MeshError(where, "empty mesh (the file is empty)")
    file_mpu, file_up = 1.0, "Z"
    if suffix in USD_FORMATS:
        v, t, file_mpu, file_up = _read_usd(path)
    else:
        v, t = _read_trimesh(path)
    mpu = file_mpu if units == "auto" else UNITS[units]
    up = file_up if up_axis == "auto" else up_axis
    if len(v):
        v = transform_points(v, meters_per_unit=mpu, up_axis=up, scale=scale, rotate_deg=rotate_deg,
                             translate=translate)
    surface = _finish(where, v, t, repair=repair)
    check_size(surface, f" (read in units of {mpu:g} m, scale {scale:g})")
    return surface


def surface_from_arrays(vertices, triangles, *, name: str = "arrays", repair: bool = False, **transform) -> Surface:
    """A checked Surface from vertices (V, 3) [m, or file units with ``meters_per_unit``]
    and triangles (T, 3); ``transform`` as ``transform_points``."""
    v = np.asarray(vertices, dtype=np.float64)
    if transform and v.ndim == 2 and v.shape[1:] == (3,) and len(v):
        v = transform_points(v, **transform)
    surface = _finish(name, v, triangles, repair=repair)
    check_size(surface)
    return surface
