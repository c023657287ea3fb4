"""Scene files: TOML -> validated scene -> bodies, collisions, drivers, simulator.

A scene is found by path, or by name among the bundled scenes (``voxcol.scenes``).
``--set KEY=VALUE`` overrides go into the parsed table before validation, so they
are checked exactly like the file. Every problem is a ``SceneError`` naming the
file, the key and what is wrong; nothing is built until the whole file is valid.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from . import schema
from .body import reference_point
from .materials import Material
from .schema import SceneError

ML = 1.0e-6  # [m^3] per millilitre
MM = 1.0e-3  # [m] per millimetre
VERTEX_SETS = {
    "slab": ("top", "bottom", "sides", "pocket"),
    "cylinder": ("top", "bottom", "side"),
    "ellipsoid": ("outer", "inner", "bottom_half"),
    "expander": ("outer", "inner", "bottom_half"),
    "mesh": ("surface", "inner", "pocket"),  # and one per region
}
POCKET_SHAPES = ("ellipsoid", "expander", "mesh")


def vertex_sets_of(body_cfg: dict) -> tuple[str, ...]:
    """The vertex set names a body of this configuration has (a mesh's regions included)."""
    return VERTEX_SETS[body_cfg["shape"]] + tuple(name for name, _ in body_cfg.get("regions", ()))


def mesh_path(source: str, body_cfg: dict) -> Path:
    """A mesh body's file: as given when absolute, else relative to the scene file's folder."""
    p = Path(body_cfg["file"]).expanduser()
    return p if p.is_absolute() else Path(source).parent / p


def bundled_scenes() -> dict[str, Path]:
    """Bundled scene names and their files."""
    root = resources.files("voxcol.scenes")
    return {Path(p.name).stem: Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml")}


def resolve(scene: str | Path) -> Path:
    """The file of a scene given by path or by bundled name."""
    p = Path(scene)
    if p.suffix == ".toml" or p.exists():
        return p
    found = bundled_scenes()
    if str(scene) in found:
        return found[str(scene)]
    raise SceneError(str(scene), "", "no such scene file or bundled scene"
                     + schema.suggest(str(scene), found) + f" (bundled: {', '.join(sorted(found)) or 'none'})")


def parse_override(item: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` -> (["a", "b", "c"], value); VALUE is TOML, else a bare string."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise SceneError("--set", item, "expected KEY=VALUE with a dotted KEY, e.g. simulation.frames=10")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key.split("."), value


@dataclass
class Scene:
    """A validated scene: its source, the checked configuration and its hash."""

    name: str
    source: str
    config: dict
    materials: dict[str, Material]
    content_hash: str  # sha256 of the validated configuration (after overrides)
    overrides: tuple[str, ...] = ()
    description: str = ""

    @property
    def simulation(self) -> dict:
        return self.config["simulation"]

    @property
    def dt(self) -> float:
        """Substep [s]."""
        s = self.simulation
        return 1.0 / (s["frame_rate"] * s["substeps"])

    def output_paths(self, usd: str | None = None, metrics: str | None = None) -> tuple[Path, Path]:
        """USD and metrics paths: arguments, else the scene's [output], else <name>.usdc/.csv."""
        out = self.config["output"]
        usd_path = Path(usd or out["usd"] or f"{self.name}.usdc")
        metrics_path = Path(metrics or out["metrics"] or usd_path.with_suffix(".csv"))
        return usd_path, metrics_path

    def build(self, device: str | None = None) -> "World":
        """Make the bodies, collisions, drivers and the simulator on ``device``."""
        return build_world(self, device)


def load_scene(scene: str | Path, overrides=()) -> Scene:
    """Read, override and validate a scene; SceneError on any problem."""
    path = resolve(scene)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(source, "", "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(source, "", f"cannot read the file: {getattr(e, 'strerror', None) or e}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(source, "", f"not valid TOML: {e}") from None
    for item in overrides:
        keys, value = parse_override(item)
        table = raw
        for i, k in enumerate(keys[:-1]):
            nxt = table.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise SceneError(source, ".".join(keys[: i + 1]), f"is not a table, cannot set {'.'.join(keys)}")
            table = nxt
        table[keys[-1]] = value
    return validate(raw, source, default_name=path.stem, overrides=tuple(overrides))


def _named_tables(source, raw, section) -> dict[str, dict]:
    tables = raw.get(section, {})
    if not isinstance(tables, dict) or not all(isinstance(v, dict) for v in tables.values()):
        raise SceneError(source, section, f"must hold named tables like [{section}.NAME], got {tables!r}")
    return tables


def _ref(source, key, value, known: dict, what: str):
    if value not in known:
        raise SceneError(source, key, f"unknown {what} {value!r}{schema.suggest(value, known)}"
                         f" (defined: {', '.join(known) or 'none'})")


def validate(raw: dict, source: str, default_name: str = "scene", overrides=()) -> Scene:
    """The validated Scene of a parsed TOML table."""
    allowed = set(schema.TOP) | set(schema.SECTIONS) | set(schema.NAMED_SECTIONS)
    for key in raw:
        if key not in allowed:
            raise SceneError(source, key, f"unknown key{schema.suggest(key, allowed)}")
    top = schema.check_table(source, "", schema.TOP, {k: raw[k] for k in schema.TOP if k in raw})
    cfg: dict[str, Any] = {"name": top["name"] or default_name, "description": top["description"]}
    if any(top["translate"]):  # kept out at zero: a scene hashes as it did before the key existed
        cfg["translate"] = top["translate"]
    for section, spec in schema.SECTIONS.items():
        cfg[section] = schema.check_table(source, section, spec, raw.get(section, {}))

    materials = {}
    cfg["materials"] = {}
    for name, table in _named_tables(source, raw, "materials").items():
        checked = schema.check_table(source, f"materials.{name}", schema.MATERIAL, table)
        try:
            materials[name] = Material(name=name, **checked)
        except ValueError as e:
            raise SceneError(source, f"materials.{name}", str(e)) from None
        cfg["materials"][name] = checked

    cfg["bodies"] = {}
    bodies_raw = _named_tables(source, raw, "bodies")
    if not bodies_raw:
        raise SceneError(source, "bodies", "a scene needs at least one [bodies.NAME] table")
    for name, table in bodies_raw.items():
        prefix = f"bodies.{name}"
        if "shape" not in table:
            raise SceneError(source, f"{prefix}.shape", "missing required key")
        shape = schema.coerce(source, f"{prefix}.shape", schema.BODY_COMMON["shape"], table["shape"])
        body = schema.check_table(source, prefix, {**schema.BODY_COMMON, **schema.BODY_SHAPES[shape]}, table)
        for layer_i, layer in enumerate(body.get("layers", ())):
            _ref(source, f"{prefix}.layers[{layer_i}].material", layer["material"], materials, "material")
        if "material" in body:
            _ref(source, f"{prefix}.material", body["material"], materials, "material")
        sets = vertex_sets_of(body)
        for s in body["fix"]:
            if s not in sets:
                raise SceneError(source, f"{prefix}.fix", f"unknown vertex set {s!r} of a {shape}"
                                 f"{schema.suggest(s, sets)} (has: {', '.join(sets)})")
        if shape == "mesh":
            if body["pocket"]:
                _ref(source, f"{prefix}.pocket", body["pocket"], bodies_raw, "body")
                other = bodies_raw.get(body["pocket"])
                if body["pocket"] == name or not isinstance(other, dict) or other.get("shape") not in POCKET_SHAPES:
                    raise SceneError(source, f"{prefix}.pocket", f"must name another ellipsoid, expander or mesh "
                                     f"body, got {body['pocket']!r}")
            clash = set(dict(body["regions"])) & set(VERTEX_SETS["mesh"])
            if clash:
                raise SceneError(source, f"{prefix}.regions", f"{sorted(clash)[0]!r} is a built-in vertex set name")
        if shape == "slab":
            total = sum(layer["thickness"] for layer in body["layers"])
            if not math.isclose(total, body["size"][2], rel_tol=0.0, abs_tol=0.5 * body["spacing"]):
                raise SceneError(source, f"{prefix}.layers", f"thicknesses sum to {total:g} m but size z is "
                                 f"{body['size'][2]:g} m")
            if body["pocket"]:
                other = bodies_raw.get(body["pocket"])
                _ref(source, f"{prefix}.pocket", body["pocket"], bodies_raw, "body")
                if body["pocket"] == name or not isinstance(other, dict) or other.get("shape") not in ("ellipsoid", "expander"):
                    raise SceneError(source, f"{prefix}.pocket", f"must name an ellipsoid or expander body, got {body['pocket']!r}")
            for a, v in enumerate(body["size"]):
                if v <= 0.0:
                    raise SceneError(source, f"{prefix}.size", f"must be positive, got {list(body['size'])}")
        if shape == "ellipsoid" and any(v <= 0.0 for v in body["semi_axes"]):
            raise SceneError(source, f"{prefix}.semi_axes", f"must be positive, got {list(body['semi_axes'])}")
        if shape == "expander":
            _check_order(source, prefix, body)
        if shape == "expander" and body["initial_fill_ml"] > body["fill_volume_ml"]:
            raise SceneError(source, f"{prefix}.initial_fill_ml",
                             f"must not exceed fill_volume_ml ({body['fill_volume_ml']:g}), got {body['initial_fill_ml']:g}")
        cfg["bodies"][name] = body

    cfg["drivers"] = {}
    for name, table in _named_tables(source, raw, "drivers").items():
        prefix = f"drivers.{name}"
        if "type" not in table:
            raise SceneError(source, f"{prefix}.type", "missing required key")
        kind = schema.coerce(source, f"{prefix}.type", schema.DRIVER_COMMON["type"], table["type"])
        drv = schema.check_table(source, prefix, {**schema.DRIVER_COMMON, **schema.DRIVER_TYPES[kind]}, table)
        _ref(source, f"{prefix}.body", drv["body"], cfg["bodies"], "body")
        shape = cfg["bodies"][drv["body"]]["shape"]
        sets = vertex_sets_of(cfg["bodies"][drv["body"]])
        times = drv["times"]
        if any(b <= a for a, b in zip(times, times[1:])) or times[0] < 0.0:
            raise SceneError(source, f"{prefix}.times", f"must be non-negative and increase strictly, got {list(times)}")
        if kind == "path":
            if drv["vertices"] not in sets:
                raise SceneError(source, f"{prefix}.vertices", f"unknown vertex set {drv['vertices']!r} of a {shape}"
                                 f"{schema.suggest(drv['vertices'], sets)}")
            if len(drv["displacements"]) != len(times):
                raise SceneError(source, f"{prefix}.displacements",
                                 f"needs one entry per time ({len(times)}), got {len(drv['displacements'])}")
        else:
            fillable = shape == "expander" or (shape == "mesh" and cfg["bodies"][drv["body"]]["shell_layers"] > 0)
            if not fillable:
                raise SceneError(source, f"{prefix}.body", f"an inflation driver needs an expander or a mesh body with "
                                 f"shell_layers > 0, {drv['body']!r} is a {shape}"
                                 + (" without a shell" if shape == "mesh" else ""))
            if len(drv["volumes_ml"]) != len(times):
                raise SceneError(source, f"{prefix}.volumes_ml",
                                 f"needs one entry per time ({len(times)}), got {len(drv['volumes_ml'])}")
            if any(v <= 0.0 for v in drv["volumes_ml"]):
                raise SceneError(source, f"{prefix}.volumes_ml", f"must be positive, got {list(drv['volumes_ml'])}")
        cfg["drivers"][name] = drv

    cfg["collisions"] = {}
    for name, table in _named_tables(source, raw, "collisions").items():
        prefix = f"collisions.{name}"
        col = schema.check_table(source, prefix, schema.COLLISION, table)
        _ref(source, f"{prefix}.body_a", col["body_a"], cfg["bodies"], "body")
        _ref(source, f"{prefix}.body_b", col["body_b"], cfg["bodies"], "body")
        if col["body_a"] == col["body_b"]:
            raise SceneError(source, f"{prefix}.body_b", f"must differ from body_a ({col['body_a']!r})")
        cfg["collisions"][name] = col

    cfg["walls"] = {}
    for name, table in _named_tables(source, raw, "walls").items():
        prefix = f"walls.{name}"
        wall = schema.check_table(source, prefix, schema.WALL, table)
        _ref(source, f"{prefix}.body", wall["body"], cfg["bodies"], "body")
        if not any(wall["normal"]):
            raise SceneError(source, f"{prefix}.normal", "must not be zero")
        cfg["walls"][name] = wall

    _check_fill_reach(source, cfg)

    if cfg["simulation"]["quasi_static"] and cfg["simulation"]["integrator"] != "implicit":
        raise SceneError(source, "simulation.quasi_static",
                         f"needs integrator = \"implicit\", got {cfg['simulation']['integrator']!r}")

    for key in ("usd", "metrics"):
        value = cfg["output"][key]
        if key == "usd" and value and Path(value).suffix not in (".usd", ".usda", ".usdc"):
            raise SceneError(source, "output.usd", f"must end in .usd, .usda or .usdc, got {value!r}")

    digest = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=list).encode()).hexdigest()
    return Scene(cfg["name"], source, cfg, materials, digest, tuple(overrides), cfg["description"])


# -- building ---------------------------------------------------------------------
@dataclass
class World:
    """Everything a scene builds, ready to step."""

    scene: Scene
    bodies: dict
    collisions: dict
    drivers: dict
    walls: dict
    simulator: Any
    expanders: dict = field(default_factory=dict)  # body name -> InflationDriver
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m] what the bodies' arrays measure from


# An order W x P x V is built when V is within these factors of the volume a thin shell
# W wide and P tall holds (``expander_order_volume_ml``): the uniform scale that makes
# it hold V then moves W and P by at most 0.8^(1/3) = 0.928 and 1.25^(1/3) = 1.077.
EXPANDER_ORDER_RANGE = (0.8, 1.25)


def resolved_preconditioner(sim_cfg: dict) -> str:
    """``simulation.preconditioner`` with "auto" resolved: the multigrid V-cycle where
    every frame is a quasi-static load step (with the two-level method CG reaches its
    200-iteration cap in every direction of implant_inflate's load steps, which
    settle with the V-cycle), the two-level method for time steps (where a V-cycle
    costs more than it saves on the CPU: README, Integrators)."""
    if sim_cfg["preconditioner"] != "auto":
        return sim_cfg["preconditioner"]
    return "multigrid" if sim_cfg["quasi_static"] else "two_level"


def expander_order_volume_ml(body_cfg: dict) -> float:
    """What a thin shell W wide and P tall holds [ml]: 2/3 pi (W/2)^2 P, the volume of the
    flattened ellipsoid of semi-axes (W/2, W/2, P/2) and of the dome (half-ellipsoid of
    height P on a flat base) alike (120 mm x 60 mm: 452.4 ml)."""
    a = 0.5 * body_cfg["base_width_mm"] * MM
    return 2.0 / 3.0 * math.pi * a * a * body_cfg["projection_mm"] * MM / ML


def expander_shape(body_cfg: dict, volume_ml: float | None = None) -> tuple[np.ndarray, float]:
    """Outer semi-axes [m] and shell thickness [m] of an ordered expander holding
    ``volume_ml`` [ml] (default: its initial fill, the shape it is built at).

    The order (base width W, projection P, nominal fill V) is the fluid's shape at the
    nominal fill: a flattened ellipsoid of semi-axes (W/2, W/2, P/2) resting on the
    chest wall, scaled by s = (V / (2/3 pi (W/2)^2 P))^(1/3) so that it holds V with
    the order's aspect W : P kept (s = 0.998 for 120 / 60 / 450; ``load_scene`` refuses
    an order whose s^3 is outside ``EXPANDER_ORDER_RANGE``). Below the nominal fill
    the shell deflates, above it stretches, with its base kept: the cavity's semi-axes
    are (A, A, C v / V), A = s W/2, C = s P/2, up to a sphere on the base at
    v = V W / P (``expander_capacity_ml``). The lattice's shell, t thick (a cell, where
    a real shell is about 1 mm), lies outside the cavity: the outer semi-axes are the
    cavity's plus t.
    """
    t = body_cfg["shell_layers"] * body_cfg["spacing"]
    nominal = body_cfg["fill_volume_ml"]
    s = (nominal / expander_order_volume_ml(body_cfg)) ** (1.0 / 3.0)
    a = s * 0.5 * body_cfg["base_width_mm"] * MM
    v = body_cfg["initial_fill_ml"] if volume_ml is None else volume_ml
    c = s * 0.5 * body_cfg["projection_mm"] * MM * v / nominal
    return np.array([a + t, a + t, c + t]), t


def expander_capacity_ml(body_cfg: dict) -> float:
    """The largest fill [ml] the shape model reaches: the cavity stretched on its kept
    base to a sphere, V W / P (900 ml for 120 / 60 / 450). More would have to stand
    taller than wide on the kept base, which the model (a flattened ellipsoid) is
    not; a real shell would widen its base."""
    return body_cfg["fill_volume_ml"] * body_cfg["base_width_mm"] / body_cfg["projection_mm"]


def _check_order(source: str, prefix: str, b: dict) -> None:
    """SceneError when W, P and V do not describe one shell (``expander_shape``)."""
    if b["projection_mm"] > b["base_width_mm"]:
        raise SceneError(source, f"{prefix}.projection_mm", f"must not exceed base_width_mm ({b['base_width_mm']:g}): "
                         f"the model stands at most as tall as wide on its base, got {b['projection_mm']:g}")
    held = expander_order_volume_ml(b)
    lo, hi = EXPANDER_ORDER_RANGE
    if not lo * held <= b["fill_volume_ml"] <= hi * held:
        raise SceneError(source, f"{prefix}.fill_volume_ml",
                         f"{b['fill_volume_ml']:g} ml does not fit base_width_mm = {b['base_width_mm']:g} and "
                         f"projection_mm = {b['projection_mm']:g}: a shell that wide and tall holds {held:.1f} ml "
                         f"(2/3 pi (W/2)^2 P), and an order between {lo:g} and {hi:g} times that "
                         f"({lo * held:.1f} to {hi * held:.1f} ml) is built")


def _check_fill_reach(source: str, cfg: dict) -> None:
    """SceneError for an expander's fill schedule beyond the shape model (the initial
    fill cannot be: it is at most the nominal fill, which is at most the capacity)."""
    for name, d in cfg["drivers"].items():
        b = cfg["bodies"][d["body"]]
        if d["type"] == "inflation" and b["shape"] == "expander" and max(d["volumes_ml"]) > expander_capacity_ml(b):
            raise SceneError(source, f"drivers.{name}.volumes_ml", _beyond(d["body"], b, d["volumes_ml"]))


def _beyond(name: str, b: dict, volumes) -> str:
    return (f"{max(volumes):g} ml is more than expander {name!r} can reach: stretched on its kept base it "
            f"holds at most {expander_capacity_ml(b):.1f} ml (V W / P), as a sphere "
            f"(got {', '.join(f'{v:g}' for v in volumes)} ml)")


def reach_extent(scene: Scene, name: str, body) -> np.ndarray | None:
    """The largest box [m] (3,) body ``name`` reaches in the run, for its voxel grid,
    or None when nothing drives it (its grid then covers its box as built).

    Each inflation driver scales the height by the shape model's: from the initial
    fill to the largest of the schedule and the initial fill (``expander_shape``);
    the base width is kept (measured: implant_inflate's base narrows from 120 to
    112 mm as it fills to 450 ml; near the capacity a shell widens by a few mm, which
    the grid's margin of one radius holds). Each
    path driver adds its displacements' range (the rest included) on every axis: the
    box swept by the body, which also holds it when the driven set moves and the
    rest stays.
    """
    drivers = [d for d in scene.config["drivers"].values() if d["body"] == name]
    if not drivers:
        return None
    x = body.positions_np()[body.surface_vertices_np]
    box = (x.max(axis=0) - x.min(axis=0)).astype(np.float64)
    extent = box.copy()
    b = scene.config["bodies"][name]
    for d in drivers:
        if d["type"] == "inflation" and b["shape"] == "mesh":
            # A mesh shell has no shape model: it may grow every way, as a sphere would.
            from .body import signed_volume

            v0 = abs(signed_volume(body.positions_np(), body.inner_surface_triangles_np))
            v1 = max(d["volumes_ml"]) * ML
            extent = np.maximum(extent, box * max(1.0, v1 / v0) ** (1.0 / 3.0))
        elif d["type"] == "inflation":
            c0 = expander_shape(b)[0][2]
            c1 = expander_shape(b, max(max(d["volumes_ml"]), b["initial_fill_ml"]))[0][2]
            extent[2] = max(extent[2], box[2] * c1 / c0)
    for d in drivers:
        if d["type"] == "path":
            disp = np.vstack([np.zeros((1, 3)), np.asarray(d["displacements"], dtype=np.float64)])
            extent += disp.max(axis=0) - disp.min(axis=0)
    return extent


ORIGIN_STEP = 2.0 ** -3  # [m]


def scene_origin(points) -> np.ndarray:
    """The world point [m] a scene's bodies are stored about: the centre of the box
    of ``points`` (the bodies' centres, in world coordinates) rounded to a multiple
    of ``ORIGIN_STEP`` (``body.reference_point``). One for all bodies, so contacts
    need no change of frame; near them, so their float32 offsets from it keep the
    resolution they would have at the world origin (a 0.3 m scene: 3e-8 m); a power
    of two, so a scene moved by a multiple of it (the bundled ones by 1 m) gets its
    origin moved by exactly that and the same local coordinates, and a scene around
    the world origin (every bundled one) keeps it."""
    return reference_point(points, ORIGIN_STEP)


def build_world(scene: Scene, device: str | None = None) -> World:
    """Bodies, collisions, drivers, walls and a checked Simulator for ``scene``."""
    import warp as wp

    from . import lattice
    from .collision import Collision, face_size
    from .drivers import FillSchedule, InflationDriver, KinematicDriver, PlaneWall, TranslationPath
    from .simulator import Simulator

    cfg, src, mats = scene.config, scene.source, scene.materials
    device = device or cfg["simulation"]["device"]
    if str(device).startswith("cuda") and not wp.is_cuda_available():
        # Asking Warp for a CUDA device here would print native driver errors first.
        raise SceneError(src, "simulation.device", f"no CUDA device on this machine for {device!r} (have: cpu)")
    try:
        wp.get_device(device)
    except Exception:
        raise SceneError(src, "simulation.device", f"no such Warp device {device!r}"
                         f" (have: {', '.join(d.alias for d in wp.get_devices())})") from None

    def build(what: str, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except SceneError:
            raise
        except ValueError as e:
            raise SceneError(src, what, str(e)) from None

    from dataclasses import replace

    from . import mesh_lattice
    from .mesh_input import read_surface

    # Bodies are built about the scene's origin (README: coordinates): positions,
    # rest lengths and volumes come from the local values the float32 arrays hold.
    # A mesh is read in world coordinates first (a scan may sit a metre out), so the
    # origin lands near its box, then moved to the origin in float64.
    shift = np.asarray(cfg.get("translate", (0.0, 0.0, 0.0)), dtype=np.float64)
    surfaces, centres = {}, []
    for name, b in cfg["bodies"].items():
        if b["shape"] == "mesh":
            surfaces[name] = build(f"bodies.{name}.file", read_surface, mesh_path(src, b), units=b["units"],
                                   up_axis=b["up_axis"], scale=b["scale"], rotate_deg=b["rotate_deg"],
                                   translate=tuple(np.add(b["translate"], b["center"]) + shift), repair=b["repair"])
            v = surfaces[name].vertices
            centres.append(0.5 * (v.min(axis=0) + v.max(axis=0)))
        else:
            centres.append(np.asarray(b["center"]) + shift)
    origin = scene_origin(centres)
    surfaces = {name: replace(s, vertices=s.vertices - origin) for name, s in surfaces.items()}

    def local(point) -> np.ndarray:
        # shift - origin first: exact (Sterbenz), so a scene moved by a multiple of
        # ORIGIN_STEP gets bit for bit the local centres it has unmoved (one float64
        # rounding more would renumber vertices on cell boundaries: vertex_order).
        return np.asarray(point, dtype=np.float64) + (shift - origin)

    def pocket_cut(b):
        """For a mesh body: a function of points -> inside the pocket's body grown by the clearance."""
        if not b["pocket"]:
            return None
        other, clearance = cfg["bodies"][b["pocket"]], b["pocket_clearance"]
        if other["shape"] == "mesh":
            query = mesh_lattice.SurfaceQuery(surfaces[b["pocket"]].vertices, surfaces[b["pocket"]].triangles, device)

            def inside(x):
                closest, _, _, within = query.query(x)
                return within | (np.linalg.norm(x - closest, axis=1) < clearance)
            return inside
        center, axes = pocket_of(b)
        return lambda x: (((x - np.asarray(center)) / np.asarray(axes)) ** 2).sum(axis=1) < 1.0

    def pocket_of(b) -> tuple | None:
        if not b.get("pocket"):
            return None
        other = cfg["bodies"][b["pocket"]]
        if other["shape"] == "expander":
            axes, _ = expander_shape(other)
            center = local(other["center"]) + np.array([0.0, 0.0, axes[2]])
        else:
            axes, center = np.asarray(other["semi_axes"]), local(other["center"])
        return tuple(center), tuple(np.asarray(axes) + b["pocket_clearance"])

    bodies = {}
    for name, b in cfg["bodies"].items():
        common = dict(center=tuple(local(b["center"])), name=name, device=device, neighbourhood=b["neighbourhood"])
        key = f"bodies.{name}"
        if b["shape"] == "slab":
            layers = [(layer["thickness"], mats[layer["material"]]) for layer in b["layers"]]
            body = build(key, lattice.slab, b["size"], b["spacing"], layers, fix_bottom=False, pocket=pocket_of(b),
                         **common)
        elif b["shape"] == "cylinder":
            body = build(key, lattice.cylinder, b["radius"], b["height"], b["spacing"], mats[b["material"]],
                         edge_radius=b["edge_radius"], **common)
        elif b["shape"] == "mesh":
            layers = [(layer["thickness"], mats[layer["material"]]) for layer in b["layers"]]
            regions = {}
            for region_name, items in b["regions"]:
                r = dict(items)
                if "point" in r:  # world coordinates in the scene, local in the body
                    regions[region_name] = mesh_lattice.Region("half_space", tuple(local(r["point"])), r["normal"])
                else:
                    regions[region_name] = mesh_lattice.Region("box", tuple(local(r["min"])), tuple(local(r["max"])))
            body = build(key, mesh_lattice.body_from_surface, surfaces[name], b["spacing"], mats[b["material"]],
                         layers=layers, shell_layers=b["shell_layers"], regions=regions, pocket=pocket_cut(b),
                         name=name, device=device, neighbourhood=b["neighbourhood"])
            for region_name in regions:
                if len(body.vertex_sets[region_name]) == 0:
                    raise SceneError(src, f"{key}.regions.{region_name}", "holds no vertex of the body")
        elif b["shape"] == "ellipsoid":
            shell = b["shell_layers"] or None
            body = build(key, lattice.ellipsoid, b["semi_axes"], b["spacing"], mats[b["material"]],
                         shell_layers=shell, shell_thickness=b["shell_thickness"] or None, **common)
        else:  # expander: centre is the middle of its base, on the chest wall
            axes, thickness = expander_shape(b)
            common["center"] = tuple(local(b["center"]) + np.array([0.0, 0.0, axes[2]]))
            body = build(key, lattice.ellipsoid, tuple(axes), b["spacing"], mats[b["material"]],
                         shell_layers=b["shell_layers"], shell_thickness=thickness, **common)
        for s in b["fix"]:
            if s not in body.vertex_sets:
                raise SceneError(src, f"{key}.fix", f"this {b['shape']} has no vertex set {s!r}")
            body.fix(body.vertex_sets[s])
        body.origin = origin.copy()
        report = getattr(body, "mesh_report", None)
        if report is not None and report.hausdorff_at is not None:
            # built about the origin: the summary names the point where the user's scan has it
            report.hausdorff_at = tuple(float(c) for c in np.add(report.hausdorff_at, origin))
        bodies[name] = body

    drivers, expanders = {}, {}
    for name, d in cfg["drivers"].items():
        key = f"drivers.{name}"
        body = bodies[d["body"]]
        if d["type"] == "path":
            path = build(key, TranslationPath, d["times"], d["displacements"])
            drivers[name] = build(key, KinematicDriver, body, body.vertex_sets[d["vertices"]], path, name=name)
        else:
            sched = build(key, FillSchedule, d["times"], np.asarray(d["volumes_ml"]) * ML)
            drivers[name] = build(key, InflationDriver, body, lattice.cavity_triangles(body), sched,
                                  bulk_modulus=d["bulk_modulus"], name=name)
            expanders[d["body"]] = drivers[name]

    collisions = {}
    for name, c in cfg["collisions"].items():
        extent = reach_extent(scene, c["body_a"], bodies[c["body_a"]])
        grid = dict(growth=c["growth"]) if extent is None else dict(extent=extent * c["growth"])
        if c["check_radius"]:
            # The vertex rules see B only through A's vertices: the radius must reach
            # the middle of A's largest surface face (measured, see face_size).
            try:
                face_size.check_radius(c["radius"], c["eliminator"], bodies[c["body_a"]], c["mode"])
            except ValueError as e:
                raise SceneError(src, f"collisions.{name}.radius", str(e)) from None
        if c["a_thickness"] is not None and c["a_thickness"] > c["thickness"]:
            raise SceneError(src, f"collisions.{name}.a_thickness", f"{c['a_thickness']:g} m exceeds the pair's "
                             f"thickness {c['thickness']:g} m (A's vertices act within at most B's thickness)")
        lo, hi = bodies[c["body_a"]].bounds()
        if c["radius"] > float(np.max(hi - lo)):
            raise SceneError(src, f"collisions.{name}.radius", f"{c['radius']:g} m is larger than the voxel grid's "
                             f"region: body A {c['body_a']!r} spans {' x '.join(f'{v:.3g}' for v in hi - lo)} m")
        collisions[name] = build(
            f"collisions.{name}", Collision, bodies[c["body_a"]], bodies[c["body_b"]], c["radius"],
            stiffness=c["stiffness"], damping=c["damping"], friction=c["friction"],
            voxel_size=c["voxel_size"] or None, power_of_two=c["power_of_two"], half=c["half"], mode=c["mode"],
            eliminator=c["eliminator"], thickness=c["thickness"], a_thickness=c["a_thickness"],
            check_radius=False, **grid)

    walls = {name: build(f"walls.{name}", PlaneWall, bodies[w["body"]], np.asarray(w["point"]) + shift, w["normal"],
                         stiffness=w["stiffness"], damping=w["damping"], name=name)
             for name, w in cfg["walls"].items()}

    sim_cfg = cfg["simulation"]
    parts = (list(bodies.values()), list(collisions.values()), list(drivers.values()), list(walls.values()))
    if sim_cfg["integrator"] == "implicit":
        from .implicit import ImplicitSimulator

        # No explicit dt check: a dt above the explicit limit is the point.
        sim = build("simulation", ImplicitSimulator, *parts, dt=scene.dt, gravity=sim_cfg["gravity"],
                    damping=sim_cfg["damping"], tolerance=sim_cfg["tolerance"],
                    max_iterations=sim_cfg["max_iterations"], threads=sim_cfg["threads"],
                    coarse=sim_cfg["coarse"], coarse_refresh=sim_cfg["coarse_refresh"],
                    preconditioner=resolved_preconditioner(sim_cfg),
                    newton_iterations=sim_cfg["newton_iterations"], newton_tolerance=sim_cfg["newton_tolerance"])
    else:
        try:
            sim = Simulator(*parts, dt=scene.dt, gravity=sim_cfg["gravity"], damping=sim_cfg["damping"],
                            threads=sim_cfg["threads"])
        except ValueError as e:
            raise SceneError(src, "simulation.substeps", str(e)) from None
    return World(scene, bodies, collisions, drivers, walls, sim, expanders, origin)
