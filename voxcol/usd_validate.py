"""Checking a written USD stage: pxr's validators plus the mesh sizes none of them checks.

``validate_stage`` is how the tests prove an output file clean; ``voxcol.usd_writer``
re-exports it.
"""

from __future__ import annotations

import os

from .usd_file import _require_pxr

try:  # Kept optional at import so that ``import voxcol`` works without usd-core.
    from pxr import Usd, UsdGeom
except ImportError:  # pragma: no cover - exercised only without usd-core
    Usd = None

__all__ = ["validate_stage"]


# Validators meant for .usdz packages only; they say nothing useful about a plain layer.
_USDZ_ONLY = {
    "usdUtilsValidators:PackageEncapsulationValidator",
    "usdUtilsValidators:RootPackageValidator",
    "usdUtilsValidators:UsdzPackageValidator",
}


def _validation_module():
    """The UsdValidation API: ``pxr.UsdValidation`` (usd-core >= 25.02) or, before it
    moved, the same classes in ``pxr.Usd`` (24.11)."""
    try:
        from pxr import UsdValidation  # noqa: PLC0415

        return UsdValidation
    except ImportError:
        if hasattr(Usd, "ValidationRegistry") and hasattr(Usd, "ValidationContext"):
            return Usd
    raise RuntimeError(f"validate_stage needs usd-core >= 24.11 (UsdValidation); this pxr is {Usd.GetVersion()}")


def _mesh_errors(stage) -> list[str]:
    """Topology and vertex-primvar sizes of every Mesh, at its first and last point sample.

    pxr's validators check stage metadata, types and composition but not whether a
    mesh's indices and per-vertex data fit its points, which is what a writer gets wrong.
    """
    out = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        samples = mesh.GetPointsAttr().GetTimeSamples()
        times = [Usd.TimeCode.Default()] + [Usd.TimeCode(t) for t in samples[:1] + samples[-1:]]
        counts = mesh.GetFaceVertexCountsAttr().Get() or []
        indices = mesh.GetFaceVertexIndicesAttr().Get() or []
        for t in times:
            points = mesh.GetPointsAttr().Get(t)
            if points is None:
                continue
            ok, why = UsdGeom.Mesh.ValidateTopology(indices, counts, len(points))
            if not ok:
                out.append(f"voxcol:MeshCheck.Topology at {prim.GetPath()} (time {t}): {why}")
            for pv in UsdGeom.PrimvarsAPI(prim).GetPrimvarsWithValues():
                if pv.GetInterpolation() != UsdGeom.Tokens.vertex or pv.IsIndexed():
                    continue
                value = pv.Get(t)
                if value is not None and len(value) != len(points):
                    out.append(f"voxcol:MeshCheck.PrimvarSize at {pv.GetAttr().GetPath()} (time {t}): "
                               f"{len(value)} values for {len(points)} points")
    return out


def validate_stage(path, *, include_warnings: bool = False, check_meshes: bool = True) -> list[str]:
    """Run all of pxr's registered UsdValidation validators on the stage at ``path``.

    Returns the messages of errors (and of warnings when ``include_warnings``), each
    prefixed with the validator's error identifier and the sites it names; an empty
    list means the stage is clean. The usdz-package validators are skipped. With
    ``check_meshes`` each Mesh's topology and vertex-primvar sizes are checked too
    (messages prefixed ``voxcol:MeshCheck``), which no pxr validator does.
    """
    _require_pxr()
    V = _validation_module()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no USD file at {path!r}")
    stage = Usd.Stage.Open(path)
    if stage is None:
        return [f"{path}: could not be opened as a USD stage"]
    registry = V.ValidationRegistry()
    names = [m.name for m in registry.GetAllValidatorMetadata() if not m.isSuite and m.name not in _USDZ_ONLY]
    context = V.ValidationContext(registry.GetOrLoadValidatorsByName(names))
    wanted = {V.ValidationErrorType.Error} | ({V.ValidationErrorType.Warn} if include_warnings else set())
    out = []
    for err in context.Validate(stage):
        if err.GetType() not in wanted:
            continue
        sites = []
        for site in err.GetSites():
            if site.IsProperty():
                sites.append(str(site.GetProperty().GetPath()))
            elif site.IsPrim():
                sites.append(str(site.GetPrim().GetPath()))
        where = f" at {', '.join(sites)}" if sites else ""
        out.append(f"{err.GetIdentifier()}{where}: {err.GetMessage()}")
    if check_meshes:
        out.extend(_mesh_errors(stage))
    return out
