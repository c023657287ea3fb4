"""Bodies from the user's meshes: reading, transforms, and every bad input (exit 2,
one line naming the file and the problem, nothing written)."""

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from voxcol.cli import main as cli_main
from voxcol.mesh_input import MeshError, edge_counts, read_surface, surface_from_arrays, transform_points

WARP_ASSETS = Path(__import__("warp").__file__).parent / "examples" / "assets"


def _sphere(radius=20.0, subdivisions=3):
    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)


# -- reading ------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_trimesh_formats_in_millimetres(tmp_path, suffix):
    m = _sphere(20.0)
    path = tmp_path / f"ball{suffix}"
    m.export(path)
    s = read_surface(path, units="mm", translate=(1.0, 1.0, 1.0))
    # An icosphere of radius 20 mm read in mm: 20 mm in metres, its centre moved by 1 m.
    assert np.allclose(s.extent, m.extents * 1e-3, rtol=1e-6)
    assert np.allclose(0.5 * (s.vertices.min(0) + s.vertices.max(0)), 1.0, atol=1e-9)
    # The file's own volume in m^3; STL and PLY store float32 (measured 3e-8 relative).
    assert math.isclose(s.volume, m.volume * 1e-9, rel_tol=1e-6)
    assert edge_counts(s.triangles) == (0, 0)


def test_usd_honours_meters_per_unit_and_up_axis(tmp_path):
    from pxr import Usd, UsdGeom, Vt

    m = trimesh.creation.box((10.0, 20.0, 40.0))  # cm, y up: 40 cm along z of the file
    path = tmp_path / "box.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    mesh = UsdGeom.Mesh.Define(stage, "/box")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(m.vertices.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(m.faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(m.faces.ravel().astype(np.int32)))
    stage.Save()
    s = read_surface(path)
    # y up turned to z up: the file's (x, y, z) extents (10, 20, 40) cm become (0.1, 0.4, 0.2) m.
    assert np.allclose(s.extent, [0.1, 0.4, 0.2], rtol=1e-6)
    assert math.isclose(s.volume, 0.1 * 0.2 * 0.4, rel_tol=1e-6)
    # Named units win over the file's.
    assert np.allclose(read_surface(path, units="mm", up_axis="Z").extent, [0.01, 0.02, 0.04], rtol=1e-6)


def test_transform_order_and_rotation():
    x = np.array([[1.0, 0.0, 0.0]])
    # scale, then rotate 90 degrees about z, then translate
    out = transform_points(x, meters_per_unit=0.001, scale=2.0, rotate_deg=(0, 0, 90), translate=(0, 0, 1))
    assert np.allclose(out, [[0.0, 0.002, 1.0]], atol=1e-15)
    assert np.allclose(transform_points(np.array([[0.0, 1.0, 0.0]]), up_axis="Y"), [[0.0, 0.0, 1.0]])


def test_inward_surface_is_flipped_and_arrays_accepted():
    m = _sphere(0.02)
    s = surface_from_arrays(m.vertices, m.faces[:, ::-1])
    assert s.volume > 0.0 and math.isclose(s.volume, m.volume, rel_tol=1e-9)


def test_warp_bunny_reads_closed():
    s = read_surface(WARP_ASSETS / "bunny.usd", scale=0.06)
    assert edge_counts(s.triangles) == (0, 0)
    assert 0.09 < s.extent.max() < 0.1  # 1.64 units tall, y up, metersPerUnit 1, times 0.06


# -- bad input --------------------------------------------------------------------------------
SCENE = """
[simulation]
frames = 1
[materials.soft]
youngs_modulus = 1.0e4
[bodies.ball]
shape = "mesh"
file = "{file}"
spacing = {spacing}
material = "soft"
{extra}
"""


def _run_bad(tmp_path, capsys, file, spacing=0.004, extra=""):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE.format(file=file, spacing=spacing, extra=extra))
    out = tmp_path / "out.usdc"
    code = cli_main(["run", str(scene), "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists() and not out.with_suffix(".csv").exists()  # nothing written
    return err


def _write(tmp_path, name, mesh):
    path = tmp_path / name
    mesh.export(path)
    return path


def test_missing_file(tmp_path, capsys):
    err = _run_bad(tmp_path, capsys, "nowhere.stl")
    assert "nowhere.stl" in err and "file not found" in err


def test_unreadable_file(tmp_path, capsys):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"ply\nformat nonsense 9.9\n\x00\x01\x02")
    err = _run_bad(tmp_path, capsys, path.name)
    assert "garbage.ply" in err and "cannot read" in err


def test_unreadable_permissions(tmp_path, capsys):
    import os

    path = _write(tmp_path, "locked.stl", _sphere(20.0))
    path.chmod(0)
    if os.access(path, os.R_OK):  # root reads anything: the check cannot be made here
        pytest.skip("running as a user who can read a mode-000 file")
    err = _run_bad(tmp_path, capsys, path.name, extra='units = "mm"')
    assert "locked.stl" in err and "cannot read" in err


def test_unknown_format(tmp_path, capsys):
    (tmp_path / "ball.step").write_text("ISO-10303-21;")
    err = _run_bad(tmp_path, capsys, "ball.step")
    assert "ball.step" in err and "unknown mesh format '.step'" in err


def test_empty_mesh(tmp_path, capsys):
    (tmp_path / "empty.obj").write_text("# nothing\n")
    err = _run_bad(tmp_path, capsys, "empty.obj")
    assert "empty.obj" in err and "empty mesh" in err


def test_open_surface_counts_boundary_edges(tmp_path, capsys):
    m = _sphere(20.0)
    m.update_faces(np.arange(len(m.faces)) != 0)  # one triangle out: a hole of 3 edges
    path = _write(tmp_path, "holed.stl", m)
    err = _run_bad(tmp_path, capsys, path.name, extra='units = "mm"')
    assert "holed.stl" in err and "open surface: 3 boundary edges" in err
    # With the repair option on, the hole is closed and the body builds.
    from voxcol.mesh_input import read_surface as rs

    s = rs(path, units="mm", repair=True)
    assert s.repaired == 3 and edge_counts(s.triangles) == (0, 0)


def test_non_manifold_edges(tmp_path, capsys):
    a, b = _sphere(20.0), _sphere(20.0)
    # a third triangle on one of a's edges (a fin): that edge is shared by three triangles
    v = np.vstack([a.vertices, [[0.0, 0.0, 0.0]]])
    e = a.faces[0][:2]
    faces = np.vstack([a.faces, [[e[0], e[1], len(v) - 1]]])
    path = tmp_path / "fin.obj"
    trimesh.Trimesh(v, faces, process=False).export(path)
    err = _run_bad(tmp_path, capsys, path.name, extra='units = "mm"\nrepair = true')
    assert "fin.obj" in err and "1 non-manifold edges" in err


def test_implausible_size_says_the_size_read(tmp_path, capsys):
    path = _write(tmp_path, "ball_mm.stl", _sphere(20.0))  # written in mm, read as metres
    err = _run_bad(tmp_path, capsys, path.name)
    assert "ball_mm.stl" in err and "implausible size" in err and "40 x 40 x 40 m" in err


def test_spacing_leaves_fewer_than_two_cells(tmp_path, capsys):
    m = trimesh.creation.box((60.0, 60.0, 6.0))  # a plate 6 mm thick
    path = _write(tmp_path, "plate.stl", m)
    err = _run_bad(tmp_path, capsys, path.name, spacing=0.004, extra='units = "mm"')
    assert "plate.stl" in err and "fewer than two cells" in err and "thinnest part (6 mm" in err
    assert "at most 3 mm" in err
