"""The bundled mesh scenes: listed, built, and run end to end with the imported
surfaces in the USD (read back with pxr)."""

import numpy as np
import pytest

import voxcol
from voxcol.cli import main as cli_main
from voxcol.scene import bundled_scenes


def test_mesh_scenes_are_bundled_with_their_meshes():
    found = bundled_scenes()
    assert {"ball_press", "planning_teardrop"} <= set(found)
    meshes = found["planning_teardrop"].parent / "meshes"
    for name in ("breast_mound.stl", "teardrop_implant.ply", "warp_sphere.usd", "README.md",
                 "make_planning_meshes.py"):
        assert (meshes / name).is_file(), name


def test_body_from_arrays():
    import trimesh

    from voxcol.mesh_lattice import body_from_arrays

    m = trimesh.creation.icosphere(subdivisions=3, radius=20.0)  # mm
    body = body_from_arrays(m.vertices, m.faces, 0.004, voxcol.Material(youngs_modulus=1e4), name="ball",
                            transform={"meters_per_unit": 1e-3, "translate": (1.0, 1.0, 1.0)})
    lo, hi = body.bounds()
    assert np.allclose(0.5 * (lo + hi), 1.0, atol=1e-4) and body.mesh_report.inverted_cells == 0


@pytest.mark.slow
def test_planning_scene_builds():
    world = voxcol.load_scene("planning_teardrop").build()
    implant, tissue = world.bodies["implant"], world.bodies["tissue"]
    for body in (implant, tissue):
        assert body.mesh_report.inverted_cells == 0
        assert body.imported_surface is not None
    assert len(tissue.vertex_sets["pocket"]) and len(tissue.vertex_sets["chest"])
    assert tissue.fixed_np[tissue.vertex_sets["chest"]].all()
    assert len(set(tissue.cell_materials_np)) == 2  # skin and fat by depth
    # At the bundled 2.5 mm the pocket leaves the tissue under the implant's rim joined to
    # the rest and no surface cell folds (at 4 mm 1 686 cells were cut off and 111 left out).
    assert tissue.mesh_report.cells_dropped == 0 and tissue.mesh_report.pillow_cells_removed == 0
    beyond = tissue.imported_surface.fit_distance > 0.15 * 0.0025
    assert beyond.sum() <= 3  # measured 1 of 3 530: the chest-wall vertex under the implant (297 at 4 mm)
    # The fill starts at the cavity the schedule names (27.78 ml, built at 4 mm; 27.46 ml before the grid's count
    # ignored a shift's rounding, 24.7 ml before the relaxed pillow).
    from voxcol.lattice import cavity_volume

    assert cavity_volume(implant) * 1e6 == pytest.approx(27.78, abs=0.05)


@pytest.mark.slow
def test_ball_press_runs_and_writes_the_imported_surface(tmp_path, capsys):
    from pxr import Usd, UsdGeom

    out = tmp_path / "ball.usdc"
    assert cli_main(["run", "ball_press", "--frames", "2", "-q", "-o", str(out)]) == 0
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ball_imported"))
    assert mesh and stage.GetPrimAtPath("/World/ball") and stage.GetPrimAtPath("/World/indenter")
    # Warp's sphere.usd has 114 vertices; they are what the USD shows, time-sampled.
    assert len(mesh.GetPointsAttr().Get(2)) == 114
    assert list(mesh.GetPointsAttr().GetTimeSamples()) == [0.0, 1.0, 2.0]


def _inverted_by_determinants(x, cells):
    """Cells with a corner or Kuhn tetrahedron of non-positive orientation: numpy's
    determinants, independent of ``cell_quality``'s triple products."""
    from voxcol.kernels.cells import KUHN_TETS

    p = x[cells]
    bad = np.zeros(len(cells), dtype=bool)
    for c in range(8):
        edges = [(p[:, c ^ (1 << a)] - p[:, c]) * (1 - 2 * ((c >> a) & 1)) for a in range(3)]
        bad |= np.linalg.det(np.stack(edges, axis=2)) <= 0.0
    for t in KUHN_TETS:
        bad |= np.linalg.det(np.stack([p[:, t[k]] - p[:, t[0]] for k in (1, 2, 3)], axis=2)) <= 0.0
    return int(bad.sum())


@pytest.mark.slow
def test_a_tangled_lattice_is_reported(tmp_path):
    # test_cells' deep press with springs alone (nu = 0.25, no volume term): cells of the
    # slab under the indenter fold from about frame 21 on (measured 85 at frame 22, none
    # before). The per-frame count, against numpy, and the run summary's warning.
    # (planning_teardrop's tissue at 4 mm was the case here: its 6 cells at the implant's
    # rim folded in frame 1 only while the cells' rest volumes were not the volume term's.)
    from voxcol.bench.common import VERTEX_RULE
    from voxcol.runner import run_scene

    overrides = [*VERTEX_RULE["cylinder_press"], "bodies.tissue.size=[0.05, 0.05, 0.03]", "materials.fat.law=\"linear\"",
                 "materials.skin.poisson_ratio=0.25", "materials.fat.poisson_ratio=0.25"]
    result = run_scene("cylinder_press", usd=tmp_path / "p.usdc", frames=24, overrides=overrides)
    tissue = result.world.bodies["tissue"]
    x = tissue.positions.numpy().astype(np.float64)
    row = result.metrics[-1]
    assert row["tissue.inverted_cells"] == _inverted_by_determinants(x, tissue.cells_np) > 0
    assert _inverted_by_determinants(tissue.rest_positions.numpy().astype(np.float64), tissue.cells_np) == 0
    assert row["indenter.inverted_cells"] == 0
    tangled = [r["frame"] for r in result.metrics if r["tissue.inverted_cells"] > 0]
    assert f"WARNING       tissue: cells inverted in {len(tangled)} of 24 frames (frames {', '.join(map(str, tangled))}; " \
        f"{row['tissue.inverted_cells']} at the last, at most {max(r['tissue.inverted_cells'] for r in result.metrics)})" \
        in result.summary()


@pytest.mark.slow
def test_the_build_notes_follow_the_mesh_line(tmp_path):
    # planning_teardrop's tissue at 4 mm: the pocket cuts the tissue under the implant's rim
    # off the rest (measured 1 686 cells), which the build notes and, since they were never
    # shown before, the summary now says, under the tissue's mesh line.
    from voxcol.runner import run_scene

    result = run_scene("planning_teardrop", usd=tmp_path / "p.usdc", frames=1, overrides=["bodies.tissue.spacing=0.004"])
    report = result.world.bodies["tissue"].mesh_report
    lines = result.summary().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  mesh          tissue: "))
    assert report.cells_dropped > 0
    assert lines[at + 1:at + 1 + len(report.notes)] == [f"                {note}" for note in report.notes]
    assert any(f"{report.cells_dropped} cells in pieces joined to the body by no face were left out" in n
               for n in report.notes)
