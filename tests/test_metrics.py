"""Positive controls for the per-frame metrics that read zero in the bundled scenes.

The bundled runs report no penetration at all, so the probe is shown here to report
vertices that are inside: placed by hand at known depths, and in a run whose
contacts are too weak to stop the indenter (checked against a numpy winding number).
"""

import numpy as np
import pytest
import warp as wp

from voxcol import Material
from voxcol.metrics import PenetrationProbe, max_displacement, vertex_areas

H = 0.01  # [m]


def probe_pair(block, device):
    """A: a 40 mm cube (4x4x4 cells at [0, 0.04]^3); B: a 2x2x2 block far outside it."""
    a = block((4, 4, 4), H, device=device)
    b = block((2, 2, 2), H, device=device, origin=(0.2, 0.2, 0.2))
    return a, b


def test_probe_counts_and_measures_vertices_placed_inside_at_known_depths(block, device):
    a, b = probe_pair(block, device)
    probe = PenetrationProbe(a, b)
    assert probe.measure() == (0, 0.0, 0.0)  # all of B outside
    x = b.positions.numpy()
    surface = b.surface_vertices_np
    assert len(surface) == 26  # 27 vertices, one interior
    # Four surface vertices of B put inside the cube, each nearest one face: depth is
    # the distance to that face. One more just outside a face, one on the far side.
    placed = {surface[0]: ((0.003, 0.020, 0.020), 0.003),   # 3 mm in through x = 0
              surface[1]: ((0.020, 0.0335, 0.021), 0.0065),  # 6.5 mm in through y = 0.04
              surface[2]: ((0.018, 0.021, 0.012), 0.012),   # 12 mm in through z = 0
              surface[3]: ((0.019, 0.020, 0.0385), 0.0015)}  # 1.5 mm in through z = 0.04
    outside = {surface[4]: (0.020, 0.020, 0.0405), surface[5]: (-0.001, 0.010, 0.010)}
    for v, (p, _) in placed.items():
        x[v] = p
    for v, p in outside.items():
        x[v] = p
    b.positions.assign(x)
    inside, fraction, deepest = probe.measure()
    assert inside == 4
    assert fraction == pytest.approx(4 / 26, rel=1e-12)
    assert deepest == pytest.approx(0.012, abs=1e-7)  # float32 positions of ~0.04 m: 4e-9 m ulp
    depth = probe.depth.numpy()
    for i, v in enumerate(surface):
        expected = placed[v][1] if v in placed else 0.0
        assert depth[i] == pytest.approx(expected, abs=1e-7), (v, depth[i], expected)


def test_probe_follows_body_a_as_it_moves(block, device):
    a, b = probe_pair(block, device)
    probe = PenetrationProbe(a, b)
    x = b.positions.numpy()
    v = b.surface_vertices_np[0]
    x[v] = (0.045, 0.020, 0.020)  # 5 mm outside the face x = 0.04
    b.positions.assign(x)
    assert probe.measure()[0] == 0
    xa = a.positions.numpy()
    xa[:, 0] += 0.008  # A slides 8 mm towards +x: the vertex is now 3 mm inside
    a.positions.assign(xa)
    inside, _, deepest = probe.measure()
    assert inside == 1 and deepest == pytest.approx(0.003, abs=1e-7)


def winding_numbers(points, vertices, triangles):
    """Generalised winding number of a closed triangle mesh at each point (numpy, van
    Oosterom & Strackee's solid angle): 1 inside, 0 outside."""
    a, b, c = (vertices[triangles[:, k]][None] - points[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
    det = np.einsum("pti,pti->pt", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pti,pti->pt", a, b) * lc + np.einsum("pti,pti->pt", b, c) * la
           + np.einsum("pti,pti->pt", c, a) * lb)
    return (2.0 * np.arctan2(det, den)).sum(axis=1) / (4.0 * np.pi)


@pytest.mark.slow
def test_a_run_with_contacts_too_weak_to_stop_the_indenter_reports_its_penetration(tmp_path):
    """The coarse press of tests/test_run.py with a contact stiffness of 1e-3 N/m, driven
    10.5 mm down: the indenter goes through the skin, and every frame's count and depth agree with a numpy
    winding number and distance on the same positions."""
    import importlib.util
    from pathlib import Path

    from pxr import Usd, UsdGeom

    from voxcol.runner import run_scene

    spec = importlib.util.spec_from_file_location("_test_run", Path(__file__).with_name("test_run.py"))
    test_run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(test_run)  # its coarse press (importlib mode puts no test module on sys.path)

    result = run_scene("cylinder_press", usd=tmp_path / "weak.usda", frames=5,
                       overrides=test_run.FAST_PRESS_LINE + [
                           "collisions.press.stiffness=0.001",  # 5e5 times weaker than the scene's
                           # 10.5 mm down instead of 3.5: the bottom face ends 5 mm inside the tissue
                           "drivers.press.displacements=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.0005], [0.0, 0.0, -0.0105]]"])
    stage = Usd.Stage.Open(str(result.usd_path))
    indenter, tissue = result.world.bodies["indenter"], result.world.bodies["tissue"]
    local = {int(v): i for i, v in enumerate(indenter.surface_vertices_np)}
    tris = np.vectorize(local.get)(indenter.surface_triangles_np)
    counts = []
    for row in result.metrics:
        frame = row["frame"]
        xa = np.array(UsdGeom.Mesh.Get(stage, "/World/indenter").GetPointsAttr().Get(frame), dtype=np.float64)
        xb = np.array(UsdGeom.Mesh.Get(stage, "/World/tissue").GetPointsAttr().Get(frame), dtype=np.float64)
        w = winding_numbers(xb, xa, tris)
        inside = w > 0.5
        assert np.all((w < 1e-3) | (w > 1 - 1e-3))  # a closed mesh: 0 or 1, nothing between
        assert row["press.inside"] == int(inside.sum()), frame
        assert row["press.inside_fraction"] == pytest.approx(inside.sum() / len(tissue.surface_vertices_np))
        counts.append(int(inside.sum()))
        if inside.any():
            # Depth: the distance to the nearest point of the indenter's surface. Sample
            # each triangle densely (barycentric grid, 1/40 of an edge) instead of
            # an exact point-triangle distance: the sampled nearest point lies within half a
            # sample cell's diagonal (under 0.15 mm for 5 mm cells) of the true one, and is never nearer.
            s = np.linspace(0.0, 1.0, 41)
            u, v = np.meshgrid(s, s)
            keep = u + v <= 1.0
            u, v = u[keep], v[keep]
            p = xa[tris]
            samples = (p[:, 0, None] * (1 - u - v)[:, None] + p[:, 1, None] * u[:, None]
                       + p[:, 2, None] * v[:, None]).reshape(-1, 3)
            d = np.array([np.min(np.linalg.norm(samples - q, axis=1)) for q in xb[inside]])
            assert row["press.max_penetration_m"] <= d.max() + 1e-6, frame
            assert row["press.max_penetration_m"] >= d.max() - 0.15e-3, frame
    # Measured (1 and 2 threads alike): nothing inside in frames 1-3 (the indenter is still above
    # the skin), then 13 tissue vertices 3.33 mm deep at frame 4 and 9 at 5.0013 mm at
    # frame 5: the bottom face is driven 5 mm below the rest surface and the skin
    # barely resists. The counts are exact; the depths are checked against numpy above.
    assert counts == [0, 0, 0, 13, 9]
    assert result.metrics[-1]["press.max_penetration_m"] == pytest.approx(5.0e-3, abs=0.05e-3)
    text = result.summary()
    deepest = max(r["press.max_penetration_m"] for r in result.metrics)
    assert f"deepest {deepest * 1e3:.3f} mm" in text


def test_vertex_areas_split_each_triangle_in_thirds(block):
    body = block((1, 1, 1), H)  # a 10 mm cube: 6 faces of 1e-4 m^2, 12 triangles
    areas = vertex_areas(body.rest_positions.numpy().astype(np.float64), body.surface_triangles_np, body.num_vertices)
    assert areas.sum() == pytest.approx(6 * H * H, rel=1e-6)  # float32 rest positions
    # Each corner carries a third of each triangle touching it: 4 or 5 of the 12.
    assert sorted(np.round(areas / (H * H / 6), 4)) == sorted(
        [float(np.sum(np.any(body.surface_triangles_np == v, axis=1))) for v in range(8)])


def test_max_displacement_is_the_largest_vertex_offset(block, device):
    body = block((2, 1, 1), H, device=device)
    assert max_displacement(body) == 0.0
    x = body.positions.numpy()
    x[3] += (0.003, -0.004, 0.0)  # 5 mm
    x[5] += (0.0, 0.0, 0.002)
    body.positions.assign(x)
    assert max_displacement(body) == pytest.approx(0.005, abs=1e-8)


def test_inverted_cells_counts_a_cell_turned_inside_out(device):
    # A 2 x 1 x 1 slab of 10 mm cells: a corner that only cell 0 holds, pushed past that
    # cell's opposite corner, turns cell 0 inside out and leaves cell 1 as it was.
    from voxcol.lattice import slab
    from voxcol.metrics import inverted_cells

    body = slab((0.02, 0.01, 0.01), H, Material(), fix_bottom=False, device=device)
    assert len(body.cells_np) == 2 and inverted_cells(body) == 0
    x0 = body.positions.numpy().copy()
    corner = int(np.argmin(x0.sum(axis=1)))  # (-10, -5, -10) mm: cell 0's corner 0 only
    assert (body.cells_np == corner).sum() == 1
    x = x0.copy()
    x[corner] += (0.003, 0.002, 0.001)  # a few mm in: distorted, not inverted
    body.positions.assign(x)
    assert inverted_cells(body) == 0
    x[corner] = x0[corner] + 1.2 * H  # beyond the opposite corner (+10 mm each way)
    body.positions.assign(x)
    assert inverted_cells(body) == 1
