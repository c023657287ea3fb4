"""Planning metrics against cases with known answers: a uniformly stretched triangle, a
rigid motion, a known pressure, a known wall. (Fill volume and pressure are the
inflation driver's, tested against the divergence theorem and p = K (V* - V)/V* in
tests/test_pressure.py.)"""

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from voxcol import Material, lattice
from voxcol.planning import (PlanningMeter, chest_wall_normal, contact_pressure, principal_stretches,
                             skin_triangles, summary_lines, volume_under)


def rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_uniformly_stretched_triangle_has_its_stretches():
    rng = np.random.default_rng(1)
    rest = rng.normal(size=(20, 3, 3))
    # Stretch 1.3 along x and 0.8 along y of a triangle lying in z = 0, then rotate and move it.
    flat = rest.copy()
    flat[:, :, 2] = 0.0
    stretched = flat * np.array([1.3, 0.8, 1.0])
    moved = stretched @ rotation(2).T + np.array([0.1, -2.0, 3.0])
    lam = principal_stretches(flat, moved)
    np.testing.assert_allclose(lam, np.tile([1.3, 0.8], (20, 1)), rtol=1e-12)
    # A rigid motion of any triangle stretches nothing.
    np.testing.assert_allclose(principal_stretches(rest, rest @ rotation(3).T + 5.0), 1.0, rtol=1e-12)
    # Equibiaxial stretch s in the triangle's own plane: both stretches s.
    lam = principal_stretches(rest, rest * 1.1)
    np.testing.assert_allclose(lam, 1.1, rtol=1e-12)


def square_patch(n, size=0.02):
    """An n x n grid of squares in z = 0, two outward (+z) triangles each."""
    g = np.linspace(0.0, size, n + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    vid = np.arange(pts.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel(), vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()
    return pts, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def test_displaced_volume_of_rigid_motions():
    pts, tris = square_patch(4)
    n = np.array([0.0, 0.0, 1.0])
    area = 0.02 ** 2
    v0 = volume_under(pts, tris, n)
    # Lifted by d along the normal: area x d.
    assert volume_under(pts + [0.0, 0.0, 0.003], tris, n) - v0 == pytest.approx(area * 0.003, rel=1e-12)
    # Slid along the plane: nothing displaced.
    assert volume_under(pts + [0.005, -0.002, 0.0], tris, n) - v0 == pytest.approx(0.0, abs=1e-18)
    # A tent: the middle vertex of a 2 x 2 patch up by h. Its six triangles (the
    # diagonals all run one way) are tetrahedra-like cones, their area x h / 3.
    pts2, tris2 = square_patch(2)
    assert np.count_nonzero((tris2 == 4).any(axis=1)) == 6
    tent = 6 * (0.01 ** 2 / 2) * 0.006 / 3
    up = pts2.copy()
    up[4, 2] = 0.006
    assert volume_under(up, tris2, n) - volume_under(pts2, tris2, n) == pytest.approx(tent, rel=1e-12)
    # The same, all of it turned and moved anywhere: the normal turns with it.
    r = rotation(4)
    assert volume_under(up @ r.T + 1.0, tris2, r @ n) - volume_under(pts2 @ r.T + 1.0, tris2, r @ n) == pytest.approx(tent, rel=1e-9)


def test_contact_pressure_of_a_known_load():
    areas = np.array([1e-4, 2e-4, 1e-4, 0.0, 3e-4])
    # 2 kPa on the first three vertices, none on the last: peak = mean = 2 kPa over 4 cm^2.
    f = np.zeros((5, 3))
    f[:3] = (2e3 * areas[:3])[:, None] * np.array([0.6, 0.0, 0.8])
    peak, p95, mean, area = contact_pressure(f, areas)
    assert (peak, p95, mean, area) == pytest.approx((2e3, 2e3, 2e3, 4e-4), rel=1e-12)
    # Doubling one vertex's force: peak 4 kPa there, mean (2 + 4 + 2 x 2) kPa cm^2 / 4 cm^2;
    # that vertex carries half the area, so 95 % of it is under 4 kPa, not 2.
    f[1] *= 2.0
    peak, p95, mean, area = contact_pressure(f, areas)
    assert (peak, p95, mean, area) == pytest.approx((4e3, 4e3, 3e3, 4e-4), rel=1e-12)
    # No force: zero, with a positive control above.
    assert contact_pressure(np.zeros((5, 3)), areas) == (0.0, 0.0, 0.0, 0.0)


def tissue_slab():
    return lattice.slab((0.04, 0.03, 0.01), 0.005, Material(youngs_modulus=3e3), center=(0.0, 0.0, 0.02),
                        fix_bottom=True, name="tissue")


def test_chest_wall_normal_from_the_wall_or_the_fixed_vertices():
    t = tissue_slab()
    no_walls = SimpleNamespace(walls={})
    np.testing.assert_allclose(chest_wall_normal(no_walls, t), [0.0, 0.0, 1.0], atol=1e-12)
    wall = SimpleNamespace(normal=np.array([0.0, 0.6, 0.8]))
    np.testing.assert_allclose(chest_wall_normal(SimpleNamespace(walls={"chest": wall}), t), [0.0, 0.6, 0.8])
    # Fixed on the top instead: the tissue lies below them, the normal points down.
    t2 = lattice.slab((0.04, 0.03, 0.01), 0.005, Material(youngs_modulus=3e3), fix_bottom=False)
    t2.fix(t2.vertex_sets["top"])
    np.testing.assert_allclose(chest_wall_normal(no_walls, t2), [0.0, 0.0, -1.0], atol=1e-6)


def world_of(tissue, force=None):
    f = np.zeros((tissue.num_vertices, 3)) if force is None else force
    pair = SimpleNamespace(body_b=tissue, contact_force_b=wp.array(f, dtype=wp.vec3))
    return SimpleNamespace(walls={}, collisions={"press": pair})


def test_planning_row_of_a_rigidly_lifted_tissue():
    t = tissue_slab()
    n = np.array([0.0, 0.0, 1.0])
    skin = skin_triangles(t, n)
    # The skin is the top face: 8 x 6 squares of 5 mm, two triangles each.
    assert len(skin) == 2 * 8 * 6
    meter = PlanningMeter(world_of(t))
    rest = t.rest_positions.numpy()
    row = meter.row()
    assert row["tissue.projection_change_m"] == 0.0 and row["tissue.displaced_volume_ml"] == 0.0
    assert row["tissue.max_skin_stretch"] == pytest.approx(1.0, abs=1e-6)
    t.positions.assign(rest + np.array([0.001, 0.0, 0.002], dtype=np.float32))
    row = meter.row()
    # float32 positions: 2 mm in 20 mm carries ~1e-9 m of rounding.
    assert row["tissue.projection_change_m"] == pytest.approx(0.002, abs=1e-8)
    assert row["tissue.displaced_volume_ml"] == pytest.approx(0.04 * 0.03 * 0.002 * 1e6, rel=1e-5)
    assert row["tissue.max_skin_stretch"] == pytest.approx(1.0, abs=1e-5)
    assert row["press.contact_area_m2"] == 0.0


def test_planning_row_finds_the_stretched_place_and_the_pressure():
    t = tissue_slab()
    rest = t.rest_positions.numpy().astype(np.float64)
    x = rest.copy()
    # Stretch the skin by 1.25 along x where x > 0.01 only (a piecewise-linear map).
    far = x[:, 0] > 0.01
    x[far, 0] = 0.01 + 1.25 * (x[far, 0] - 0.01)
    t.positions.assign(x.astype(np.float32))
    force = np.zeros((t.num_vertices, 3))
    top = t.vertex_sets["top"]
    middle = top[np.argmin(np.linalg.norm(rest[top, :2], axis=1))]
    force[middle] = [0.0, 0.0, -0.05]
    row = PlanningMeter(world_of(t, force)).row()
    assert row["tissue.max_skin_stretch"] == pytest.approx(1.25, rel=1e-5)
    assert row["tissue.max_skin_stretch_at_x_m"] > 0.01
    # The middle top vertex carries a sixth of six 5 mm x 5 mm half-squares: 25 mm^2.
    assert row["press.contact_area_m2"] == pytest.approx(25e-6, rel=1e-5)
    assert row["press.peak_contact_pressure_Pa"] == pytest.approx(0.05 / 25e-6, rel=1e-5)
    assert row["press.mean_contact_pressure_Pa"] == pytest.approx(0.05 / 25e-6, rel=1e-5)
    lines = summary_lines([dict(row, frame=1)])
    assert "largest skin stretch 1.250" in lines[0] and "peak contact pressure 2000 Pa" in lines[1]


def test_the_stretched_place_is_reported_in_world_coordinates():
    """The arrays hold offsets from the scene's origin (README: coordinates); the
    stretch's place is where the user put the tissue. At rest every skin triangle has
    stretch 1, so both worlds report the same triangle, moved by exactly the shift."""
    from voxcol.scene import load_scene

    base = PlanningMeter(load_scene("cylinder_press").build()).row()
    moved = PlanningMeter(load_scene("cylinder_press", overrides=["translate=[1, 1, 1]"]).build()).row()
    for axis in "xyz":
        key = f"tissue.max_skin_stretch_at_{axis}_m"
        # 1 m plus float64 rounding of the sum (the local values are the same bits).
        assert moved[key] - base[key] == pytest.approx(1.0, abs=1e-12)


def test_p95_contact_pressure_is_what_95_percent_of_the_contact_area_carries_at_most():
    # Against an independent count: each vertex's area in whole 1 mm^2 tiles, every tile
    # a sample of its vertex's pressure, and the ceil(0.95 n)-th smallest tile.
    from voxcol.planning import contact_pressure

    rng = np.random.default_rng(7)
    tiles = rng.integers(1, 40, 200)  # [mm^2]
    pressure = rng.uniform(10.0, 5000.0, 200)  # [Pa]
    areas = tiles * 1e-6
    forces = np.zeros((230, 3))
    forces[:200, 2] = -pressure * areas
    all_areas = np.concatenate([areas, np.full(30, 1e-6)])  # 30 vertices without force: not in contact
    peak, p95, mean, area = contact_pressure(forces, all_areas)
    samples = np.sort(np.repeat(pressure, tiles))
    assert p95 == pytest.approx(samples[int(np.ceil(0.95 * len(samples))) - 1], rel=1e-12)
    assert peak == pytest.approx(pressure.max(), rel=1e-12) and area == pytest.approx(areas.sum(), rel=1e-12)
    assert mean == pytest.approx((pressure * areas).sum() / areas.sum(), rel=1e-12)
    # One spike on a small vertex sets the peak, not the p95.
    forces[0, 2], all_areas[0] = -1e6 * 1e-7, 1e-7
    spiked = contact_pressure(forces, all_areas)
    assert spiked[0] == pytest.approx(1e6) and spiked[1] < 5000.0
