"""The scene-file schema: every key, its type, unit, default and limits.

One table serves three ends: validating a scene (``voxcol.scene``), suggesting the
nearest valid key for a typo, and writing the scene-file reference in the README
(``python -m voxcol.schema`` prints it; a test keeps the README in step).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, fields
from typing import Any

from .collision.eliminator import ELIMINATORS
from .materials import LAWS, Material

REQUIRED = object()


class SceneError(ValueError):
    """A scene that cannot be run: names the file, the key and the problem."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = source, key, problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class Field:
    """One key of the scene file."""

    kind: str  # float, int, bool, str, vec3, floats, vec3s, strs, layers
    default: Any = REQUIRED
    unit: str = ""
    doc: str = ""
    low: float | None = None  # inclusive unless low_open
    high: float | None = None  # inclusive
    low_open: bool = False
    choices: tuple | None = None

    def limits(self) -> str:
        parts = []
        if self.choices:
            parts.append(" | ".join(str(c) for c in self.choices))
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"<= {self.high:g}")
        return ", ".join(parts)


def _material_fields() -> dict[str, Field]:
    units = {"youngs_modulus": "Pa", "density": "kg/m^3", "viscosity": "Pa*s"}
    docs = {
        "youngs_modulus": "small-strain Young's modulus",
        "density": "mass density",
        "viscosity": "Kelvin-Voigt viscosity: damping along each spring",
        "law": "spring law",
        "cubic_coefficient": "k3/k1 of the cubic law",
        "exponential_rate": "b of the exponential law",
        "knee_strain": "strain where the bilinear law changes slope",
        "knee_stiffness_ratio": "slope above the knee over the slope below (bilinear)",
        "strain_limit": "largest |strain| expected; the stability check uses the tangent there",
        "poisson_ratio": "Poisson ratio: 0.25 is the spring lattice's own; above it a cell volume term is added",
    }
    out = {}
    for f in fields(Material):
        if f.name == "name":
            continue
        if f.name == "law":
            out["law"] = Field("str", f.default, "", docs["law"], choices=LAWS)
            continue
        if f.name == "poisson_ratio":
            out[f.name] = Field("float", f.default, "-", docs[f.name], low=0.25, high=0.49)
            continue
        low_open = f.name in ("youngs_modulus", "density", "exponential_rate", "knee_strain",
                              "knee_stiffness_ratio", "strain_limit")
        out[f.name] = Field("float", f.default, units.get(f.name, "-"), docs[f.name], low=0.0, low_open=low_open,
                            high=0.99 if f.name == "strain_limit" else None)
    return out


TOP = {
    "name": Field("str", None, "", "scene name (default: the file name)"),
    "description": Field("str", "", "", "one line shown by `voxcol scenes`"),
    "translate": Field("vec3", (0.0, 0.0, 0.0), "m", "moves every body and wall by this vector (e.g. into "
                       "scanner coordinates); results do not depend on it (README: coordinates)"),
}

SIMULATION = {
    "frame_rate": Field("float", 30.0, "Hz", "frames per simulated second (USD timeCodesPerSecond)", low=0.0, low_open=True),
    "substeps": Field("int", 100, "-", "time steps per frame: dt = 1/(frame_rate*substeps)", low=1),
    "frames": Field("int", 30, "-", "frames to simulate", low=1),
    "gravity": Field("vec3", (0.0, 0.0, -9.81), "m/s^2", "gravitational acceleration"),
    "damping": Field("float", 0.0, "1/s", "global mass-proportional damping rate", low=0.0),
    "device": Field("str", "cpu", "", "Warp device: cpu or cuda[:N]"),
    "threads": Field("int", 0, "-", "CPU threads per substep: 0 = all cores, 1 = one launch per kernel (ignored on CUDA)", low=0),
    "integrator": Field("str", "explicit", "", "time stepping: explicit (symplectic Euler, dt checked against the "
                        "stability limit) or implicit (linearly implicit backward Euler, a CG solve per substep, "
                        "no dt limit)",
                        choices=("explicit", "implicit")),
    "tolerance": Field("float", 1.0e-3, "-", "implicit: relative residual (norm of r over norm of b) at which CG stops", low=0.0,
                       low_open=True),
    "max_iterations": Field("int", 200, "-", "implicit: CG iterations at most per substep", low=1),
    "coarse": Field("float", 4.0, "-", "implicit: edge of the two-level preconditioner's aggregates in lattice spacings "
                    "(grown until its coarse unknowns fit the cap); 0 = block Jacobi alone", low=0),
    "coarse_refresh": Field("int", 8, "-", "implicit: frames between rebuilds of the coarse matrix", low=1),
    "preconditioner": Field("str", "auto", "", "implicit: CG's preconditioner: two_level (block Jacobi plus "
                            "the aggregates' coarse solve), jacobi, multigrid (a V-cycle on nested trilinear "
                            "grids, rebuilt every coarse_refresh frames, in a load step when CG slows down), or "
                            "auto: multigrid where quasi_static, else two_level",
                            choices=("auto", "two_level", "jacobi", "multigrid")),
    "newton_iterations": Field("int", 1, "-", "implicit: Newton iterations per substep at most (1: linearly implicit; "
                               "more: the incremental potential minimised with an Armijo line search)", low=1),
    "newton_tolerance": Field("float", 1.0e-3, "N", "implicit, newton_iterations > 1: largest net force on a free "
                              "vertex of a substep's equation at which its Newton iterations stop", low=0.0,
                              low_open=True),
    "quasi_static": Field("bool", False, "", "implicit only: each frame is a load step (drivers and fill at the "
                          "frame's time) solved to equilibrium, not time-stepped; substeps are not used"),
    "equilibrium_tolerance": Field("float", 1.0e-4, "N", "quasi-static: largest net force on a free vertex at "
                                   "equilibrium", low=0.0, low_open=True),
    "equilibrium_step_tolerance": Field("float", 0.0, "m", "quasi-static: largest move of a free vertex along "
                                        "the last Newton direction (the whole step, before the line search and the "
                                        "step cap) at equilibrium, beside equilibrium_tolerance: a soft mode (the "
                                        "expander sliding in its pocket) meets the force test still moving; 0: the "
                                        "force test alone", low=0.0),
    "equilibrium_max_steps": Field("int", 100, "-", "quasi-static: Newton iterations per load step at most", low=1),
    "equilibrium_step": Field("float", 1.0, "s", "quasi-static: the implicit step h; large: near Newton steps on "
                              "the elastic energy, smaller: more mass regularisation (slower, steadier)",
                              low=0.0, low_open=True),
}

OUTPUT = {
    "usd": Field("str", None, "", "USD file (.usd, .usda, .usdc); default <name>.usdc in the working directory"),
    "metrics": Field("str", None, "", "per-frame metrics CSV; default beside the USD with .csv"),
    "pressure_color_max": Field("float", 2000.0, "Pa", "contact pressure shown as full red", low=0.0, low_open=True),
    "displacement_color_max": Field("float", 0.01, "m", "displacement shown as full colour", low=0.0, low_open=True),
}

BODY_COMMON = {
    "shape": Field("str", REQUIRED, "", "lattice builder", choices=("slab", "cylinder", "ellipsoid", "expander", "mesh")),
    "spacing": Field("float", REQUIRED, "m", "target lattice spacing", low=0.0, low_open=True),
    "center": Field("vec3", (0.0, 0.0, 0.0), "m", "slab: centre of its top face; mesh: added to translate; others: centre"),
    "fix": Field("strs", (), "", "vertex sets pinned in place (e.g. [\"bottom\"])"),
    "neighbourhood": Field("int", 26, "-", "links per cell: 26 (with body diagonals) or 18", choices=(18, 26)),
}

BODY_SHAPES = {
    "slab": {
        "size": Field("vec3", REQUIRED, "m", "extent (x, y, z); top face at center z"),
        "layers": Field("layers", REQUIRED, "", "[{thickness [m], material}] from the top down; thicknesses sum to size z"),
        "pocket": Field("str", "", "", "name of an ellipsoid or expander body whose shape is cut out of the slab"),
        "pocket_clearance": Field("float", 0.0, "m", "gap added around the pocket's body", low=0.0),
    },
    "cylinder": {
        "radius": Field("float", REQUIRED, "m", "radius", low=0.0, low_open=True),
        "height": Field("float", REQUIRED, "m", "height along z", low=0.0, low_open=True),
        "material": Field("str", REQUIRED, "", "name of a [materials] table"),
        "edge_radius": Field("float", 0.0, "m", "both end faces' rims rounded to this radius (0: sharp); at most "
                             "the radius and half the height", low=0.0),
    },
    "ellipsoid": {
        "semi_axes": Field("vec3", REQUIRED, "m", "semi-axes (a, b, c)"),
        "material": Field("str", REQUIRED, "", "name of a [materials] table"),
        "shell_layers": Field("int", 0, "-", "0: solid; 1 or 2: closed shell that many cells thick", low=0, high=2),
        "shell_thickness": Field("float", 0.0, "m", "shell thickness (0: shell_layers * spacing)", low=0.0),
    },
    "expander": {
        "base_width_mm": Field("float", REQUIRED, "mm", "base width as ordered", low=0.0, low_open=True),
        "projection_mm": Field("float", REQUIRED, "mm", "projection at full fill as ordered", low=0.0, low_open=True),
        "fill_volume_ml": Field("float", REQUIRED, "ml", "nominal fill volume as ordered", low=0.0, low_open=True),
        "initial_fill_ml": Field("float", REQUIRED, "ml", "fill at the start of the run (the shell is built at this shape)",
                                 low=0.0, low_open=True),
        "material": Field("str", REQUIRED, "", "shell material (name of a [materials] table)"),
        "shell_layers": Field("int", 1, "-", "shell thickness in cells", low=1, high=2),
    },
}

BODY_SHAPES["mesh"] = {
    "file": Field("str", REQUIRED, "", "closed surface mesh (.stl, .obj, .ply, .usd, .usda, .usdc), relative to the scene file"),
    "units": Field("str", "auto", "", "the file's length unit (auto: a USD file's metersPerUnit, else m)",
                   choices=("auto", "m", "dm", "cm", "mm", "um", "in")),
    "up_axis": Field("str", "auto", "", "the file's up axis, turned to z (auto: a USD file's upAxis, else Z)",
                     choices=("auto", "Y", "Z")),
    "scale": Field("float", 1.0, "-", "uniform scale after the units", low=0.0, low_open=True),
    "rotate_deg": Field("vec3", (0.0, 0.0, 0.0), "deg", "rotation about x, then y, then z (fixed axes), after the scale"),
    "translate": Field("vec3", (0.0, 0.0, 0.0), "m", "offset after the rotation"),
    "repair": Field("bool", False, "", "close small holes (trimesh) instead of refusing an open surface"),
    "material": Field("str", REQUIRED, "", "material below the layers (name of a [materials] table)"),
    "layers": Field("layers", (), "", "[{thickness [m], material}] from the outer surface in (skin, ...): by cell depth"),
    "shell_layers": Field("int", 0, "-", "0: solid; n: a closed shell round a fillable cavity, the cells less than (n + 0.85) h deep",
                          low=0, high=3),
    "regions": Field("regions", (), "", "vertex sets by position: {NAME = {point, normal}} (the half-space "
                                        "(x - point).normal >= 0) or {NAME = {min, max}} (a box) [m]"),
    "pocket": Field("str", "", "", "name of an ellipsoid, expander or mesh body whose shape is cut out"),
    "pocket_clearance": Field("float", 0.0, "m", "gap added around the pocket's body", low=0.0),
}

DRIVER_TYPES = {
    "path": {
        "body": Field("str", REQUIRED, "", "driven body"),
        "vertices": Field("str", REQUIRED, "", "driven vertex set of that body (e.g. \"top\")"),
        "times": Field("floats", REQUIRED, "s", "keyframe times, increasing"),
        "displacements": Field("vec3s", REQUIRED, "m", "offsets from rest at those times (linear in between)"),
    },
    "inflation": {
        "body": Field("str", REQUIRED, "", "expander body (a shell)"),
        "times": Field("floats", REQUIRED, "s", "schedule times, increasing"),
        "volumes_ml": Field("floats", REQUIRED, "ml", "target fill at those times (linear in between)"),
        "bulk_modulus": Field("float", 2.0e5, "Pa", "fill fluid's stiffness: p = K*(V_target - V)/V_target",
                              low=0.0, low_open=True),
    },
}
DRIVER_COMMON = {"type": Field("str", REQUIRED, "", "driver kind", choices=tuple(DRIVER_TYPES))}

COLLISION = {
    "body_a": Field("str", REQUIRED, "", "body A: the grid is fixed to it"),
    "body_b": Field("str", REQUIRED, "", "body B: its vertices query the grid"),
    "radius": Field("float", REQUIRED, "m", "contact radius r", low=0.0, low_open=True),
    "stiffness": Field("float", REQUIRED, "N/m", "penalty stiffness per contact", low=0.0, low_open=True),
    "damping": Field("float", 0.0, "N*s/m", "damping of the approach speed per contact", low=0.0),
    "friction": Field("float", 0.0, "-", "Coulomb friction coefficient", low=0.0),
    "voxel_size": Field("float", 0.0, "m", "voxel edge (0: from the radius)", low=0.0),
    "power_of_two": Field("bool", True, "", "round the voxel size up to a power of two"),
    "half": Field("bool", False, "", "grid covers only the half of A that faces B"),
    "growth": Field("float", 1.0, "-", "grid sized for the largest box A reaches in the run (its drivers) times this", low=1.0),
    "mode": Field("str", "radius", "", "detector rule", choices=("radius", "voxel")),
    "eliminator": Field("str", "line", "", "force rule", choices=ELIMINATORS),
    "thickness": Field("float", 2.0e-4, "m", "contact thickness delta of the 'surface' rule (B's vertices on "
                                             "A's triangles)", low=0.0, low_open=True),
    "a_thickness": Field("float", None, "m", "the 'surface' rule's thickness for A's vertices on B's triangles, "
                                             "at most thickness (unset: half the thickness; = thickness for one "
                                             "thickness both ways)", low=0.0, low_open=True),
    "check_radius": Field("bool", True, "", "refuse a radius below what the vertex rule needs on A's measured "
                                            "largest surface face (README: the radius rule)"),
}

WALL = {
    "body": Field("str", REQUIRED, "", "body kept on the positive side of the plane"),
    "point": Field("vec3", (0.0, 0.0, 0.0), "m", "a point of the plane"),
    "normal": Field("vec3", (0.0, 0.0, 1.0), "-", "plane normal, pointing to the allowed side"),
    "stiffness": Field("float", REQUIRED, "N/m", "penalty stiffness per vertex", low=0.0, low_open=True),
    "damping": Field("float", 0.0, "N*s/m", "damping of the approach speed per vertex", low=0.0),
}

SECTIONS = {
    "simulation": SIMULATION,
    "output": OUTPUT,
}
NAMED_SECTIONS = ("materials", "bodies", "drivers", "collisions", "walls")


def suggest(word: str, options) -> str:
    """' (did you mean "x"?)' for the closest of ``options``, or ''."""
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.5)
    return f' (did you mean "{close[0]}"?)' if close else ""


def coerce(source: str, key: str, spec: Field, value):
    """``value`` checked against ``spec``: the converted value, or SceneError."""
    def fail(problem):
        raise SceneError(source, key, problem)

    def number(v, what="a number"):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            fail(f"must be {what}, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            fail(f"must be finite, got {v!r}")
        return x

    k = spec.kind
    if k == "float":
        out = number(value)
    elif k == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"must be an integer, got {value!r}")
        out = int(value)
    elif k == "bool":
        if not isinstance(value, bool):
            fail(f"must be true or false, got {value!r}")
        out = value
    elif k == "str":
        if not isinstance(value, str):
            fail(f"must be a string, got {value!r}")
        out = value
    elif k == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            fail(f"must be a list of 3 numbers, got {value!r}")
        out = tuple(number(v, "a list of 3 numbers") for v in value)
    elif k == "floats":
        if not isinstance(value, (list, tuple)) or not value:
            fail(f"must be a non-empty list of numbers, got {value!r}")
        out = tuple(number(v, "a list of numbers") for v in value)
    elif k == "vec3s":
        if not isinstance(value, (list, tuple)) or not value:
            fail(f"must be a non-empty list of [x, y, z], got {value!r}")
        out = tuple(coerce(source, f"{key}[{i}]", Field("vec3"), v) for i, v in enumerate(value))
    elif k == "strs":
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            fail(f"must be a list of strings, got {value!r}")
        out = tuple(value)
    elif k == "regions":
        if not isinstance(value, dict):
            fail(f"must be a table of named regions, e.g. {{ chest = {{ point = [0, 0, 0.01], normal = [0, 0, -1] }} }}, "
                 f"got {value!r}")
        half = {"point": Field("vec3", REQUIRED, "m"), "normal": Field("vec3", REQUIRED, "-")}
        box = {"min": Field("vec3", REQUIRED, "m"), "max": Field("vec3", REQUIRED, "m")}
        items = []
        for name, region in value.items():
            spec_r = half if isinstance(region, dict) and ("point" in region or "normal" in region) else box
            r = check_table(source, f"{key}.{name}", spec_r, region)
            if spec_r is half and not any(r["normal"]):
                fail(f"{name}: normal must not be zero")
            if spec_r is box and any(a > b for a, b in zip(r["min"], r["max"])):
                fail(f"{name}: min must not exceed max, got {list(r['min'])} and {list(r['max'])}")
            items.append((name, tuple(sorted(r.items()))))
        out = tuple(items)
    elif k == "layers":
        if not isinstance(value, (list, tuple)) or not value:
            fail(f"must be a non-empty list of {{thickness = ..., material = ...}}, got {value!r}")
        layer_spec = {"thickness": Field("float", REQUIRED, "m", low=0.0, low_open=True),
                      "material": Field("str", REQUIRED)}
        out = tuple(check_table(source, f"{key}[{i}]", layer_spec, v) for i, v in enumerate(value))
    else:  # pragma: no cover - a schema bug, not a user error
        raise AssertionError(k)
    if spec.choices is not None and out not in spec.choices:
        fail(f"must be one of {', '.join(map(str, spec.choices))}, got {value!r}{suggest(str(value), map(str, spec.choices))}")
    for x in (out if k in ("floats",) else (out,) if k in ("float", "int") else ()):
        if spec.low is not None and (x < spec.low or (spec.low_open and x == spec.low)):
            fail(f"must be {'>' if spec.low_open else '>='} {spec.low:g}, got {x!r}")
        if spec.high is not None and x > spec.high:
            fail(f"must be <= {spec.high:g}, got {x!r}")
    return out


def check_table(source: str, prefix: str, spec: dict[str, Field], table) -> dict:
    """A table checked against ``spec``: unknown and missing keys, types, limits, defaults."""
    if not isinstance(table, dict):
        raise SceneError(source, prefix, f"must be a table, got {table!r}")
    for key in table:
        if key not in spec:
            raise SceneError(source, f"{prefix}.{key}" if prefix else key,
                             f"unknown key{suggest(key, spec)}")
    out = {}
    for key, f in spec.items():
        full = f"{prefix}.{key}" if prefix else key
        if key in table:
            out[key] = coerce(source, full, f, table[key])
        elif f.default is REQUIRED:
            raise SceneError(source, full, "missing required key")
        else:
            out[key] = f.default
    return out


def reference_markdown() -> str:
    """The scene-file reference as Markdown tables, one per section."""
    lines = []

    def table(title, spec, note=""):
        lines.append(f"#### `{title}`" + (f" — {note}" if note else ""))
        lines.append("")
        lines.append("| key | type | unit | default | limits | meaning |")
        lines.append("|---|---|---|---|---|---|")
        for key, f in spec.items():
            default = "required" if f.default is REQUIRED else ("—" if f.default in (None, (), "") else f"`{_toml(f.default)}`")
            lines.append(f"| `{key}` | {f.kind} | {f.unit or ''} | {default} | {f.limits()} | {f.doc} |")
        lines.append("")

    table("top level", TOP)
    table("[simulation]", SIMULATION)
    table("[output]", OUTPUT)
    table("[materials.NAME]", _material_fields(), "any number of named materials")
    table("[bodies.NAME]", BODY_COMMON, "any number of bodies; then the keys of its shape")
    for shape, spec in BODY_SHAPES.items():
        table(f"[bodies.NAME] shape = \"{shape}\"", spec)
    table("[drivers.NAME]", DRIVER_COMMON, "then the keys of its type")
    for kind, spec in DRIVER_TYPES.items():
        table(f"[drivers.NAME] type = \"{kind}\"", spec)
    table("[collisions.NAME]", COLLISION, "one per body pair; any number")
    table("[walls.NAME]", WALL, "fixed rigid planes")
    return "\n".join(lines)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


MATERIAL = _material_fields()

if __name__ == "__main__":
    print(reference_markdown())
