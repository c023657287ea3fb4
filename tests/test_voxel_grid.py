"""The voxel grid: formula (1), power-of-two sizing, the counting sort, the moving anchor."""

import numpy as np
import pytest
import warp as wp

from voxcol import Material
from voxcol.collision import Collision, Initializer, VoxelData, VoxelDetector, voxel_size_for
from voxcol.collision.initializer import grid_shape
from voxcol.lattice import slab

SOFT = Material(youngs_modulus=3e3, density=1000.0)


def _pair(device, gap=0.0, spacing=0.01):
    a = slab((0.06, 0.05, 0.04), spacing, SOFT, center=(0.0, 0.0, 0.0), name="a", device=device)
    b = slab((0.05, 0.04, 0.03), spacing, SOFT, center=(0.003, 0.002, 0.03 + gap), fix_bottom=False,
             name="b", device=device)
    return a, b


@pytest.mark.parametrize("r, v", [(0.01, 2.0 ** -6), (0.5, 0.5), (3.0, 4.0), (2.0 ** -10, 2.0 ** -10),
                                  (0.0078125 * 1.0000001, 2.0 ** -6)])
def test_voxel_size_is_the_next_power_of_two(r, v):
    assert voxel_size_for(r) == v
    assert voxel_size_for(r) >= r
    assert voxel_size_for(r, power_of_two=False) == r


def test_formula_one_against_numpy(device):
    v = 2.0 ** -5
    dims, shift = (10, 7, 12), (5, 2, 9)
    data = VoxelData(dims, shift, v, 1, device=device)
    x0 = np.array([0.1, -0.2, 0.3], dtype=np.float32)
    data.bounds.assign(np.stack([x0 - 0.05, x0 + 0.05]).astype(np.float32))
    x0 = (np.float32(0.5) * ((x0 - np.float32(0.05)) + (x0 + np.float32(0.05)))).astype(np.float32)
    rng = np.random.default_rng(3)
    pts = x0 + rng.uniform(-0.5, 0.5, (4000, 3)).astype(np.float32)
    # points exactly on voxel faces, on the lower border (inside) and the upper (outside)
    faces = x0 + (rng.integers(-12, 12, (500, 3)) * v).astype(np.float32)
    lower = x0 - np.array(shift, np.float32) * np.float32(v)
    upper = lower + np.array(dims, np.float32) * np.float32(v)
    borders = np.array([lower, upper, lower + [0, 0, v / 2], [upper[0], lower[1], lower[2]]], dtype=np.float32)
    pts = np.concatenate([pts, faces, borders]).astype(np.float32)
    got = data.voxel_indices(pts)
    want = np.floor((pts - x0) * np.float32(1.0 / v)).astype(np.int64) + np.array(shift)
    outside = np.any((want < 0) | (want >= np.array(dims)), axis=1)
    want[outside] = -1
    np.testing.assert_array_equal(got, want)
    assert np.all(got[-4] == 0) and np.all(got[-3] == -1) and np.all(got[-1] == -1)
    assert np.all(got[-2] == [0, 0, 0])
    assert 0 < outside.sum() < len(pts)


def test_grid_shape_covers_box_and_margin():
    dims, shift = grid_shape((0.1, 0.2, 0.0), 0.01, 2.0 ** -6)
    v = 2.0 ** -6
    for axis, e in enumerate((0.1, 0.2, 0.0)):
        assert shift[axis] * v >= e / 2 + 0.01
        assert (dims[axis] - shift[axis]) * v > e / 2 + 0.01
        assert dims[axis] == 2 * shift[axis]


def test_counting_sort_groups_vertices_and_drops_the_outside(device):
    v = 0.125
    data = VoxelData((4, 4, 4), (2, 2, 2), v, 600, device=device)
    data.bounds.assign(np.zeros((2, 3), np.float32))
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.7, 0.7, (600, 3)).astype(np.float32)
    pa = wp.array(pts, dtype=wp.vec3, device=device)
    verts = np.arange(0, 600, dtype=np.int32)
    det = VoxelDetector(data, wp.array(verts, dtype=wp.int32, device=device),
                        wp.zeros(0, dtype=wp.int32, device=device), v, track_anchor=False)
    det.detect(pa, pa)
    ijk = np.floor(pts / v).astype(np.int64) + 2
    inside = np.all((ijk >= 0) & (ijk < 4), axis=1)
    lists = data.voxel_lists()
    want = {}
    for i in np.flatnonzero(inside):
        want.setdefault(tuple(ijk[i]), []).append(i)
    assert set(lists) == set(want)
    for key, members in want.items():
        assert sorted(lists[key].tolist()) == members
    assert int(data.dropped.numpy()[0]) == int((~inside).sum())
    assert data.occupancy().sum() == inside.sum()


def test_grid_follows_body_a(device):
    a, b = _pair(device)
    col = Collision(a, b, 0.004, stiffness=100.0, check_radius=False)
    col.apply()
    lo, hi = a.bounds()
    np.testing.assert_allclose(col.data.anchor, 0.5 * (lo + hi), atol=1e-6)
    before = col.data.voxel_indices(a.positions.numpy()[a.surface_vertices_np])
    shift = np.array([0.0137, -0.021, 0.008], np.float32)
    a.positions.assign(a.positions.numpy() + shift)
    origin0 = col.data.origin
    col.apply()
    np.testing.assert_allclose(col.data.origin - origin0, shift, atol=1e-6)
    after = col.data.voxel_indices(a.positions.numpy()[a.surface_vertices_np])
    # The body moved, its vertices stay in the same voxels of the grid, but for
    # lattice vertices that lie on a voxel face, which rounding may tip to either side.
    assert np.abs(before - after).max() <= 1
    assert np.mean(np.all(before == after, axis=1)) > 0.8
    assert int(col.data.dropped.numpy()[0]) == 0


def test_half_covers_only_the_side_facing_b(device):
    a, b = _pair(device)  # B lies above A (+z)
    full = Collision(a, b, 0.006, stiffness=100.0, check_radius=False)
    half = Collision(a, b, 0.006, stiffness=100.0, half=True, check_radius=False)
    half.apply()
    full.apply()
    lo, hi = a.bounds()
    assert (half.data.half_axis, half.data.half_sign) == (2, 1)
    x0 = 0.5 * (lo + hi)
    assert half.data.origin[2] < x0[2] and x0[2] - half.data.origin[2] < 0.006 + half.data.voxel_size + 1e-9
    assert half.data.upper[2] >= hi[2] + 0.006
    np.testing.assert_allclose(half.data.origin[:2], full.data.origin[:2])
    # Measured 400 of 640 voxels: 5 of the full grid's 8 layers in z, x and y unchanged.
    assert half.data.num_voxels <= 0.625 * full.data.num_voxels
    # The lower half of A is outside the half grid and is dropped there.
    inside = np.all(half.data.voxel_indices(a.positions.numpy()[a.surface_vertices_np]) >= 0, axis=1)
    z = a.positions.numpy()[a.surface_vertices_np, 2]
    assert np.all(inside[z > x0[2] + 1e-6]) and not np.any(inside[z < x0[2] - 0.006 - half.data.voxel_size])
    # Both find the same contacts, since they all lie on the facing side.
    b.positions.assign(b.positions.numpy() - np.array([0, 0, 0.002], np.float32))
    full.apply()
    half.apply()
    assert full.num_contacts > 0
    pf, _ = full.contacts()
    ph, _ = half.contacts()
    assert sorted(map(tuple, pf)) == sorted(map(tuple, ph))


def test_growth_and_extent_size_the_grid(device):
    a, b = _pair(device)
    g1 = Initializer(0.004).build(a, b)
    g2 = Initializer(0.004, growth=2.0).build(a, b)
    g3 = Initializer(0.004, extent=0.3).build(a, b)
    assert all(n2 > n1 for n1, n2 in zip(g1.dims, g2.dims))
    assert all(s * g3.voxel_size >= 0.15 + 0.004 for s in g3.shift)


def test_over_budget_grid_is_refused_with_sizes(device):
    a, b = _pair(device)
    with pytest.raises(ValueError, match=r"voxel grid of \d+ x \d+ x \d+ = \d+ voxels .*voxel_budget=1000"):
        Collision(a, b, 0.001, stiffness=1.0, voxel_budget=1000, check_radius=False)


@pytest.mark.parametrize("kwargs, word", [
    ({"radius": -1.0}, "radius"), ({"radius": float("nan")}, "radius"),
    ({"radius": 0.01, "voxel_size": 0.001}, "voxel_size"), ({"radius": 0.01, "growth": 0.5}, "growth"),
    ({"radius": 0.01, "mode": "sphere"}, "mode"), ({"radius": 0.01, "voxel_budget": 0}, "voxel_budget"),
    ({"radius": 0.01, "extent": (1, 2)}, "extent"), ({"radius": 0.01, "half": 1}, "half"),
])
def test_initializer_validates(kwargs, word):
    with pytest.raises(ValueError, match=word):
        Initializer(**kwargs)
