"""USD output of a simulation run: one stage, one surface mesh per body, one time sample a frame.

Direct ``pxr`` code is used rather than ``warp.render.UsdRenderer``: the renderer
re-authors topology as time samples, writes no extent, no per-vertex primvars other
than colour and no layer metadata, and adds its own lights, a scaled ``/root`` Xform and
xform ops per mesh. We need per-vertex analysis primvars (displacement, contact
pressure), topology authored once, ``customLayerData`` with the run's provenance,
time-sampled extent, ``metersPerUnit`` and a crash-safe temporary file that is renamed
into place, none of which the renderer offers without reaching into its stage. With
``Vt.*Array.FromNumpy`` a frame is a handful of bulk copies, so nothing is lost in speed.

Layout of the stage::

    /World                 Xform, the default prim
    /World/<body name>     Mesh of the body's surface only (the surface vertices,
                           renumbered 0..S-1 in ascending body-vertex order)
    /World/<body>_imported for a body built from the user's mesh (voxcol.mesh_lattice):
                           that mesh's own vertices and triangles, moved with the
                           cells embedding them, with the same primvars
                           (bodyVertexIndex -1: its points are no body vertices)
                           and ``fitDistance`` (float, stage units, default time
                           only): each vertex's rest distance from the lattice's
                           outer surface, where the imported shape is not the
                           simulated one

Per mesh, authored once (default time): ``faceVertexCounts``, ``faceVertexIndices``,
``orientation`` rightHanded, ``subdivisionScheme`` none, ``doubleSided`` false, the rest
surface as default ``points``/``extent``, and the int primvar ``bodyVertexIndex``
(vertex interpolation: the body vertex each point is). Per frame, at time code = frame
index: ``points``, ``extent``, and vertex-interpolated primvars ``displacement``
(float3, current minus rest), ``displacementMagnitude`` (float), ``contactPressure``
(float [Pa]) and ``displayColor``; plus the custom attributes
``voxcol:colorQuantity`` (token: which quantity the colours show) and
``voxcol:colorScaleMax`` (float: the value drawn at the hot end of the colour map).

Lengths (points, extent, displacement) are in stage units, i.e. metres divided by
``meters_per_unit`` (metres for the default 1.0); pressure is always [Pa].

Points are world coordinates: each body's ``origin`` (``Body.origin``, the point its
float32 arrays measure from) is added back in float64 before the one rounding to the
file's float32, so every reader of ``points`` sees the user's coordinates, with no
xform op to apply (a translate op on each mesh would keep the local values'
resolution, but a reader that takes ``points`` as they are, as most scripts do, would
see coordinates nobody gave). The displacement is computed from the local values.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from . import _checks
from .usd_file import AUTOSAVE_BYTES, USD_EXTENSIONS, OutputError, UsdFile, _require_pxr
from .usd_validate import validate_stage

try:  # Kept optional at import so that ``import voxcol`` works without usd-core.
    from pxr import Sdf, Tf, Usd, UsdGeom, Vt
except ImportError:  # pragma: no cover - exercised only without usd-core
    Usd = None

# The file lifecycle lives in voxcol.usd_file and validation in voxcol.usd_validate;
# their public names (and AUTOSAVE_BYTES) stay importable from here, where callers find them.
__all__ = ["UsdWriter", "OutputError", "validate_stage", "USD_EXTENSIONS"]

# Base tints cycle over bodies: soft pinkish tissue first, then grey-blue, sand, green.
_TINTS = (
    (0.85, 0.62, 0.58),
    (0.55, 0.62, 0.72),
    (0.80, 0.74, 0.55),
    (0.55, 0.72, 0.58),
)
# Colour map stops (t in [0, 1]): the tint at 0, then a shared hot end so that the same
# value looks alike on every body at the top of the scale.
_PRESSURE_STOPS = ((0.5, (1.00, 0.80, 0.15)), (1.0, (0.80, 0.05, 0.05)))
_DISPLACEMENT_STOPS = ((0.5, (0.30, 0.80, 0.95)), (1.0, (0.10, 0.15, 0.75)))


def _metadata_value(key: str, value):
    """A value customLayerData can hold (str, bool, int, float, nested dict), or ValueError."""
    if isinstance(value, (str, bool)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, Mapping):
        return {str(k): _metadata_value(f"{key}.{k}", v) for k, v in value.items()}
    raise ValueError(f"metadata {key!r} must be a str, int, float, bool or dict, got {type(value).__name__}")


def _colormap(t: np.ndarray, tint, stops) -> np.ndarray:
    """RGB (S, 3) float32 for values ``t`` in [0, 1], piecewise linear from ``tint``."""
    xs = np.array([0.0] + [s[0] for s in stops])
    cs = np.array([tint] + [s[1] for s in stops], dtype=np.float64)
    out = np.empty((len(t), 3), dtype=np.float32)
    for ch in range(3):
        out[:, ch] = np.interp(t, xs, cs[:, ch])
    return out


def _host(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` (numpy or Warp array) as a float64 numpy array of ``shape``."""
    if hasattr(value, "numpy") and callable(value.numpy):
        value = value.numpy()
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


class _MeshOut:
    """What the writer keeps per body: the prim's attributes and the surface maps."""

    def __init__(self, body, prim_path: str, tint):
        self.name = body.name
        self.path = prim_path
        self.num_vertices = body.num_vertices
        self.surface = np.asarray(body.surface_vertices_np, dtype=np.int64)
        self.rest = body.rest_positions.numpy()[self.surface].astype(np.float64)
        self.origin = np.asarray(body.origin, dtype=np.float64)  # [m], added back to what is written
        local = np.full(body.num_vertices, -1, dtype=np.int64)
        local[self.surface] = np.arange(len(self.surface))
        self.face_indices = local[np.asarray(body.surface_triangles_np, dtype=np.int64)].astype(np.int32)
        self.tint = tuple(float(c) for c in tint)
        self.attrs: dict = {}

    def world(self, x: np.ndarray) -> np.ndarray:
        """Body-local positions [m] (float64) in world coordinates, as the file holds
        them: the origin is added in float64, then the sum is rounded once to the
        file's float32 (half an ulp: 0.06 um at 1 m). Added only when not zero, so a
        body at the origin is written bit for bit as stored (x + 0.0 turns -0.0 into 0.0)."""
        return x + self.origin if self.origin.any() else x


class _ImportedOut(_MeshOut):
    """The user's own surface of a body from a mesh (``voxcol.mesh_lattice.ImportedSurface``),
    written beside the lattice's: its vertices follow the cells that embed them."""

    def __init__(self, body, prim_path: str, tint):
        imported = body.imported_surface
        self.name = body.name
        self.path = prim_path
        self.num_vertices = body.num_vertices
        self.imported = imported
        self.surface = np.arange(len(imported.rest))  # bodyVertexIndex: -1, these are no body vertices
        self.rest = imported.positions(_host(f"{body.name}: rest positions", body.rest_positions, (body.num_vertices, 3)))
        self.face_indices = np.asarray(imported.triangles, dtype=np.int32)
        self.origin = np.asarray(body.origin, dtype=np.float64)  # [m], added back to what is written
        self.tint = tuple(float(c) for c in tint)
        self.attrs: dict = {}


class UsdWriter(UsdFile):
    """Writes the frames of one run to a USD stage, safely against crashes and Ctrl-C.

    path: the output file, ending in .usd or .usdc (binary crate) or .usda (text).
    bodies: the ``voxcol.Body`` objects to write; each becomes the mesh
        ``/World/<name>`` (the name made a valid USD identifier, unique by a suffix).
    frame_rate: frames per second of simulated time [Hz]; set as the stage's
        timeCodesPerSecond and framesPerSecond, so time code = frame index.
    up_axis: "Y" or "Z" (the only up axes USD knows).
    meters_per_unit: the stage's linear unit [m]; positions given in [m] are divided
        by it when written.
    metadata: stored as the root layer's ``customLayerData`` (str keys; str, int,
        float, bool or nested dict values), e.g. voxcol and Warp versions, device,
        thread count, scene hash.
    doc: the layer's documentation string (a default describes the contents).
    max_pressure: contact pressure [Pa] drawn at the hot end of the colour map;
    max_displacement: displacement magnitude [m] drawn at the hot end. When a limit is
        None each frame scales to its own largest value over all bodies, and colours
        are then not comparable between frames; give both for a run. Either can be
        changed later with ``set_color_limits``.
    colors: optional {body name: (r, g, b)} base tints in [0, 1]; others cycle a
        built-in palette.
    autosave_bytes: crate output (.usd/.usdc) is saved to the temporary file whenever
        this much time-sample data [bytes] is unsaved, which bounds the memory a long
        run holds (see ``AUTOSAVE_BYTES``); None saves only on ``flush``/``close``.
        Ignored for .usda, where every save rewrites the whole text and the layer
        keeps all samples in memory anyway.

    The file is written safely as ``voxcol.usd_file.UsdFile`` describes: in a
    temporary file renamed onto ``path`` by ``close()``, removed by ``abort()`` or a
    failed save (``OutputError``), closed on leaving a ``with`` block. Problems with
    the path (extension, missing or read-only directory) raise at construction,
    before any simulation work.

    Colours (``displayColor``, vertex interpolation): per body and frame, if any of
    its surface points has contact pressure > 0 the colours map pressure (tint ->
    yellow -> red), else displacement magnitude (tint -> cyan -> blue); values at 0
    show the body's tint. The quantity shown and the scale are time-sampled in
    ``voxcol:colorQuantity`` and ``voxcol:colorScaleMax``.
    """

    def __init__(
        self,
        path,
        bodies: Iterable,
        *,
        frame_rate: float,
        up_axis: str = "Z",
        meters_per_unit: float = 1.0,
        metadata: Mapping | None = None,
        doc: str | None = None,
        max_pressure: float | None = None,
        max_displacement: float | None = None,
        colors: Mapping | None = None,
        autosave_bytes: int | None = AUTOSAVE_BYTES,
    ):
        _require_pxr()
        ext = self._set_path(path)
        self.frame_rate = _checks.positive("frame_rate", frame_rate)
        self.meters_per_unit = _checks.positive("meters_per_unit", meters_per_unit)
        axis = str(up_axis).upper()
        if axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
        self.up_axis = axis
        self.bodies = list(bodies)
        if not self.bodies:
            raise ValueError("UsdWriter needs at least one body")
        names = [b.name for b in self.bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique, got {names}")
        self.set_color_limits(max_pressure=max_pressure, max_displacement=max_displacement)
        meta = {str(k): _metadata_value(str(k), v) for k, v in (metadata or {}).items()}

        self._create_stage(ext, autosave_bytes, lambda: self._author_static(meta, doc, colors or {}))

    # -- set-up -------------------------------------------------------------------
    def _author_static(self, meta: dict, doc: str | None, colors: Mapping):
        stage = self._stage
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if self.up_axis == "Y" else UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, self.meters_per_unit)
        stage.SetTimeCodesPerSecond(self.frame_rate)
        stage.SetFramesPerSecond(self.frame_rate)
        stage.SetStartTimeCode(0.0)
        stage.SetEndTimeCode(0.0)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        layer = stage.GetRootLayer()
        layer.customLayerData = meta
        layer.documentation = doc if doc is not None else (
            "voxcol simulation output: surface meshes of "
            + ", ".join(repr(b.name) for b in self.bodies)
            + f" at {self.frame_rate:g} frames/s (time code = frame index). Per-vertex primvars: "
            "displacement, displacementMagnitude (stage units), contactPressure [Pa], bodyVertexIndex."
        )

        unknown = set(colors) - {b.name for b in self.bodies}
        if unknown:
            raise ValueError(f"colors name bodies that are not written: {sorted(unknown)}")
        used: set[str] = set()
        self._meshes: dict[str, _MeshOut] = {}
        self._imported: dict[str, _ImportedOut] = {}  # body name -> its imported surface, where it has one
        for i, body in enumerate(self.bodies):
            ident = Tf.MakeValidIdentifier(body.name)
            candidate, k = ident, 2
            while candidate in used:
                candidate, k = f"{ident}_{k}", k + 1
            used.add(candidate)
            tint = _checks.vector3(f"colors[{body.name!r}]", colors[body.name]) if body.name in colors else _TINTS[i % len(_TINTS)]
            m = _MeshOut(body, f"/World/{candidate}", tint)
            if len(m.surface) == 0:
                raise ValueError(f"{body.name}: has no surface triangles to write")
            self._define_mesh(m)
            self._meshes[body.name] = m
            if getattr(body, "imported_surface", None) is not None:
                candidate, k = f"{ident}_imported", 2
                while candidate in used:
                    candidate, k = f"{ident}_imported_{k}", k + 1
                used.add(candidate)
                im = _ImportedOut(body, f"/World/{candidate}", tint)
                self._define_mesh(im)
                pv = UsdGeom.PrimvarsAPI(self._stage.GetPrimAtPath(im.path))
                pv.GetPrimvar("bodyVertexIndex").Set(Vt.IntArray.FromNumpy(np.full(len(im.rest), -1, dtype=np.int32)))
                if body.imported_surface.fit_distance is not None:
                    pv.CreatePrimvar("fitDistance", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(
                        Vt.FloatArray.FromNumpy(self._to_stage_units(body.imported_surface.fit_distance)))
                self._imported[body.name] = im

    def _define_mesh(self, m: _MeshOut):
        mesh = UsdGeom.Mesh.Define(self._stage, m.path)
        prim = mesh.GetPrim()
        n_faces = len(m.face_indices)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(n_faces, 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(m.face_indices.ravel())))
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr(False)
        # Rest geometry as the default value, so the mesh is whole at the default time
        # and in tools that ignore time samples.
        rest = self._to_stage_units(m.world(m.rest))
        m.attrs["points"] = mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rest))
        m.attrs["extent"] = mesh.CreateExtentAttr(self._extent(rest))
        pv = UsdGeom.PrimvarsAPI(prim)
        vertex = UsdGeom.Tokens.vertex
        idx = pv.CreatePrimvar("bodyVertexIndex", Sdf.ValueTypeNames.IntArray, vertex)
        idx.Set(Vt.IntArray.FromNumpy(m.surface.astype(np.int32)))
        for name, type_name in (
            ("displacement", Sdf.ValueTypeNames.Vector3fArray),
            ("displacementMagnitude", Sdf.ValueTypeNames.FloatArray),
            ("contactPressure", Sdf.ValueTypeNames.FloatArray),
        ):
            m.attrs[name] = pv.CreatePrimvar(name, type_name, vertex).GetAttr()
        color = mesh.CreateDisplayColorPrimvar(vertex)
        m.attrs["displayColor"] = color.GetAttr()
        m.attrs["colorQuantity"] = prim.CreateAttribute("voxcol:colorQuantity", Sdf.ValueTypeNames.Token, custom=True)
        m.attrs["colorScaleMax"] = prim.CreateAttribute("voxcol:colorScaleMax", Sdf.ValueTypeNames.Float, custom=True)

    def _to_stage_units(self, x: np.ndarray) -> np.ndarray:
        if self.meters_per_unit != 1.0:
            x = x / self.meters_per_unit
        return np.ascontiguousarray(x, dtype=np.float32)

    @staticmethod
    def _extent(points32: np.ndarray):
        return Vt.Vec3fArray.FromNumpy(np.stack([points32.min(axis=0), points32.max(axis=0)]))

    # -- public -------------------------------------------------------------------
    @property
    def prim_paths(self) -> dict[str, str]:
        """{body name: mesh prim path}."""
        return {name: m.path for name, m in self._meshes.items()}

    def set_color_limits(self, *, max_pressure: float | None = None, max_displacement: float | None = None):
        """Fix the colour scale: pressure [Pa] and displacement magnitude [m] at the hot end.

        None lets each later frame scale to its own largest value.
        """
        self.max_pressure = None if max_pressure is None else _checks.positive("max_pressure", max_pressure)
        self.max_displacement = None if max_displacement is None else _checks.positive("max_displacement", max_displacement)

    def update_metadata(self, metadata: Mapping):
        """Add or replace ``customLayerData`` entries (e.g. wall time at the end of a run)."""
        self._check_open()
        layer = self._stage.GetRootLayer()
        data = dict(layer.customLayerData)
        data.update({str(k): _metadata_value(str(k), v) for k, v in metadata.items()})
        layer.customLayerData = data

    def write_frame(
        self,
        frame_index: int,
        positions_by_body: Mapping | None = None,
        contact_pressure_by_body: Mapping | None = None,
    ):
        """Time-sample every body at time code ``frame_index``.

        positions_by_body: {body name: (N, 3) [m] positions of all N body vertices,
            about the body's ``origin`` as its arrays hold them} (numpy or Warp
            arrays); None reads each body's ``positions`` now. Every
            body must be given.
        contact_pressure_by_body: {body name: (N,) [Pa]}; a body left out, or None,
            has 0 pressure.
        Writing a frame index again replaces that frame.
        """
        self._check_open()
        if isinstance(frame_index, bool) or not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
            raise ValueError(f"frame_index must be a non-negative integer, got {frame_index!r}")
        frame_index = int(frame_index)
        if positions_by_body is None:
            positions_by_body = {b.name: b.positions for b in self.bodies}
        pressures = contact_pressure_by_body or {}
        for what, given in (("positions_by_body", positions_by_body), ("contact_pressure_by_body", pressures)):
            unknown = set(given) - set(self._meshes)
            if unknown:
                raise ValueError(f"{what} names unknown bodies {sorted(unknown)}; known: {sorted(self._meshes)}")
        missing = set(self._meshes) - set(positions_by_body)
        if missing:
            raise ValueError(f"frame {frame_index}: positions_by_body lacks bodies {sorted(missing)}")

        # Everything is computed before anything is authored, so that a bad input
        # leaves no half-written frame behind.
        imported_frame = {}
        frame = {}
        for name, m in self._meshes.items():
            full = _host(f"{name}: positions", positions_by_body[name], (m.num_vertices, 3))
            x = full[m.surface]
            if not np.all(np.isfinite(x)):
                raise ValueError(f"frame {frame_index}: {name} has non-finite positions on its surface")
            if name in pressures and pressures[name] is not None:
                p = _host(f"{name}: contact pressure", pressures[name], (m.num_vertices,))[m.surface]
                if not np.all(np.isfinite(p)):
                    raise ValueError(f"frame {frame_index}: {name} has non-finite contact pressure")
            else:
                p = np.zeros(len(m.surface))
            d = x - m.rest
            frame[name] = (x, d, np.linalg.norm(d, axis=1), p)
            if name in self._imported:
                im = self._imported[name]
                xi = im.imported.positions(full)
                pi = np.zeros(len(xi))
                if name in pressures and pressures[name] is not None:
                    pi = im.imported.pressure(_host(f"{name}: contact pressure", pressures[name], (m.num_vertices,)))
                di = xi - im.rest
                imported_frame[name] = (xi, di, np.linalg.norm(di, axis=1), pi)

        auto_p = max((float(f[3].max()) for f in frame.values()), default=0.0)
        auto_d = max((float(f[2].max()) for f in frame.values()), default=0.0)
        scale_p = self.max_pressure if self.max_pressure is not None else (auto_p if auto_p > 0.0 else 1.0)
        scale_d = self.max_displacement if self.max_displacement is not None else (auto_d if auto_d > 0.0 else 1.0)

        t = Usd.TimeCode(frame_index)
        nbytes = 0
        outs = [(m, frame[name]) for name, m in self._meshes.items()]
        outs += [(self._imported[name], f) for name, f in imported_frame.items()]
        for m, (x, d, dmag, p) in outs:
            points = self._to_stage_units(m.world(x))
            a = m.attrs
            a["points"].Set(Vt.Vec3fArray.FromNumpy(points), t)
            a["extent"].Set(self._extent(points), t)
            a["displacement"].Set(Vt.Vec3fArray.FromNumpy(self._to_stage_units(d)), t)
            a["displacementMagnitude"].Set(Vt.FloatArray.FromNumpy(self._to_stage_units(dmag)), t)
            a["contactPressure"].Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(p, dtype=np.float32)), t)
            if np.any(p > 0.0):
                quantity, value, scale, stops = "contactPressure", p, scale_p, _PRESSURE_STOPS
            else:
                quantity, value, scale, stops = "displacementMagnitude", dmag, scale_d, _DISPLACEMENT_STOPS
            rgb = _colormap(np.clip(value / scale, 0.0, 1.0), m.tint, stops)
            a["displayColor"].Set(Vt.Vec3fArray.FromNumpy(rgb), t)
            a["colorQuantity"].Set(quantity, t)
            a["colorScaleMax"].Set(float(scale), t)
            # float32 per point: points, displacement, colour (3 each), magnitude and
            # pressure (1 each); the extent's 6 and the colour scale's 1.
            nbytes += 4 * (11 * len(points) + 7)

        first = frame_index if not self._frames else min(frame_index, int(self._stage.GetStartTimeCode()))
        last = frame_index if not self._frames else max(frame_index, int(self._stage.GetEndTimeCode()))
        self._frames.append(frame_index)
        self._stage.SetStartTimeCode(float(first))  # not min(self._frames): O(frames) a frame
        self._stage.SetEndTimeCode(float(last))
        self._authored(nbytes)

    def __repr__(self) -> str:
        state = "aborted" if self._aborted else "closed" if self._closed else "open"
        return f"UsdWriter({self.path!r}, {len(self._meshes)} bodies, {len(self._frames)} frames, {state})"
