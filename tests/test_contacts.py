"""find_contacts against brute-force references: radius mode and the paper's voxel mode."""

import numpy as np
import pytest

from voxcol.collision import find_contacts, voxel_size_for


def _brute(a, b, r, roi=None):
    """Reference pairs (i, j) with |a_i - b_j| < r, and the pairs too close to r to call."""
    a32, b32 = np.asarray(a, np.float32).astype(np.float64), np.asarray(b, np.float32).astype(np.float64)
    ia, ib = np.arange(len(a)), np.arange(len(b))
    if roi is not None:
        lo, hi = (np.asarray(v, float) for v in roi)
        ia = ia[np.all((np.asarray(a) >= lo) & (np.asarray(a) <= hi), axis=1)]
        ib = ib[np.all((np.asarray(b) >= lo) & (np.asarray(b) <= hi), axis=1)]
    d = np.linalg.norm(a32[ia][:, None, :] - b32[ib][None, :, :], axis=2)
    close = np.argwhere(d < r)
    ambiguous = np.argwhere(np.abs(d - r) <= 1e-5 * max(r, 1e-3))
    return (np.stack([ia[close[:, 0]], ib[close[:, 1]]], axis=1) if len(close) else np.zeros((0, 2), int),
            {(ia[i], ib[j]) for i, j in ambiguous})


def _assert_same(got, a, b, r, roi=None):
    want, ambiguous = _brute(a, b, r, roi)
    g = {tuple(p) for p in got.tolist()} - ambiguous
    w = {tuple(p) for p in want.tolist()} - ambiguous
    assert g == w
    assert got.dtype.kind == "i" and got.shape[1] == 2
    assert len(got) == len(set(map(tuple, got.tolist())))
    assert np.array_equal(got, got[np.lexsort((got[:, 1], got[:, 0]))])


@pytest.mark.parametrize("seed", range(12))
def test_radius_mode_matches_brute_force(seed, device):
    rng = np.random.default_rng(seed)
    na, nb = rng.integers(1, 700, size=2)
    spread = 10.0 ** rng.uniform(-2, 1)
    r = spread * 10.0 ** rng.uniform(-2.0, -0.3)
    centre = rng.uniform(-5, 5, 3)
    a = centre + rng.uniform(-spread, spread, (na, 3)) * rng.uniform(0.2, 1.0, 3)
    b = centre + rng.uniform(-spread, spread, (nb, 3)) + rng.uniform(-spread, spread, 3) * 0.3
    got = find_contacts(a, b, r, device=device)
    _assert_same(got, a, b, r)


def test_points_on_voxel_faces_and_grid_borders(device):
    """Lattice points whose coordinates are exact multiples of the (power-of-two) voxel."""
    r = 0.25
    v = voxel_size_for(r)
    g = np.arange(-4, 5) * v
    a = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    b = a + np.array([0.2, 0.0, 0.0])  # partners 0.2 away, across every voxel face
    b = np.concatenate([b, a + [0.0, 0.0, 0.26], a[:20] + [-0.24, 0, 0], a + [0.0, v, 0.0]])
    got = find_contacts(a, b, r, device=device)
    _assert_same(got, a, b, r)
    # the grid border: A's extreme points have partners just outside A's box
    edge = np.array([[4 * v + 0.249, 0.0, 0.0], [-4 * v - 0.249, 0.0, 0.0], [0.0, 0.0, 4 * v + 0.251]])
    got = find_contacts(a, edge, r, device=device)
    _assert_same(got, a, edge, r)
    assert {tuple(p) for p in got[:, 1:].tolist()} == {(0,), (1,)}


@pytest.mark.parametrize("seed", range(4))
def test_region_of_interest(seed, device):
    rng = np.random.default_rng(100 + seed)
    a = rng.uniform(0, 1, (500, 3))
    b = rng.uniform(0, 1, (400, 3))
    roi = (rng.uniform(0, 0.4, 3), rng.uniform(0.5, 1.0, 3))
    r = 0.08
    got = find_contacts(a, b, r, roi=roi, device=device)
    _assert_same(got, a, b, r, roi)
    inside = lambda p: np.all((p >= roi[0]) & (p <= roi[1]), axis=1)  # noqa: E731
    assert np.all(inside(a[got[:, 0]])) and np.all(inside(b[got[:, 1]]))
    # a point exactly on the roi's face counts (inclusive)
    a2 = np.array([[0.5, 0.5, 0.5]])
    b2 = np.array([[0.5, 0.5, 0.55]])
    assert len(find_contacts(a2, b2, 0.1, roi=([0, 0, 0], [0.5, 0.5, 0.55]), device=device)) == 1
    assert len(find_contacts(a2, b2, 0.1, roi=([0, 0, 0], [0.5, 0.5, 0.54]), device=device)) == 0


def test_tiny_radius_in_a_large_box_uses_bounded_memory(device):
    rng = np.random.default_rng(7)
    a = rng.uniform(-1000.0, 1000.0, (300, 3))
    b = np.concatenate([a[:50] + rng.normal(0, 1e-4, (50, 3)), rng.uniform(-1000, 1000, (300, 3))])
    r = 1e-3  # a dense grid at v = r would hold 8e18 voxels
    got = find_contacts(a, b, r, device=device)
    _assert_same(got, a, b, r)
    assert len(got) >= 40
    got_small = find_contacts(a, b, r, device=device, voxel_budget=64)
    np.testing.assert_array_equal(got, got_small)


def test_dense_cluster_and_many_pairs(device):
    """All points in one voxel's worth of space: many pairs, capacity regrows."""
    rng = np.random.default_rng(8)
    a = rng.uniform(0, 0.1, (400, 3))
    b = rng.uniform(0, 0.1, (300, 3))
    got = find_contacts(a, b, 0.2, device=device)
    assert len(got) == 400 * 300
    _assert_same(got, a, b, 0.2)


def _voxel_reference(a, b, v):
    a32 = np.asarray(a, np.float32)
    b32 = np.asarray(b, np.float32)
    x0 = np.float32(0.5) * (a32.min(axis=0) + a32.max(axis=0))
    inv = np.float32(1.0 / v)
    ka = np.floor((a32 - x0) * inv).astype(np.int64)
    kb = np.floor((b32 - x0) * inv).astype(np.int64)
    cells = {}
    for i, k in enumerate(map(tuple, ka)):
        cells.setdefault(k, []).append(i)
    rows = []
    for j, k in enumerate(map(tuple, kb)):
        members = cells.get(k)
        if not members:
            continue
        d2 = np.sum((a32[members] - b32[j]).astype(np.float32) ** 2, axis=1, dtype=np.float32)
        best = min(zip(d2, members))  # ties to the lower index
        rows.append((best[1], j))
    rows = np.array(rows, dtype=np.int64).reshape(-1, 2)
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))] if len(rows) else rows


@pytest.mark.parametrize("seed", range(6))
def test_voxel_mode_matches_its_rule(seed, device):
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(5, 600))
    a = rng.uniform(-1, 1, (n, 3))
    b = rng.uniform(-1.2, 1.2, (int(rng.integers(5, 600)), 3))
    if seed % 2:  # coarse integer-like coordinates: many exact voxel faces and ties
        a = np.round(a * 8) / 8
        b = np.round(b * 8) / 8
    r = float(rng.uniform(0.05, 0.4))
    got = find_contacts(a, b, r, mode="voxel", device=device)
    want = _voxel_reference(a, b, voxel_size_for(r))
    np.testing.assert_array_equal(got, want)
    assert len(np.unique(got[:, 1])) == len(got)  # one row per colliding B point


def test_voxel_mode_is_order_independent(device):
    # B is exactly equidistant (in float32 too) from A points 0 and 1, in one voxel
    a = np.array([[0.625, 0.625, 0.875], [0.625, 0.875, 0.625], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    b = np.array([[0.625, 0.625, 0.625]])
    got = find_contacts(a, b, 2.0, mode="voxel", device=device)
    got_rev = find_contacts(a[::-1], b, 2.0, mode="voxel", device=device)
    assert got.tolist() == [[0, 0]]
    assert got_rev.tolist() == [[2, 0]]  # reversed, the same two points are 3 and 2: the lower wins


def test_empty_inputs_and_validation(device):
    a = np.zeros((3, 3))
    assert find_contacts(np.zeros((0, 3)), a, 0.1, device=device).shape == (0, 2)
    assert find_contacts(a, np.zeros((0, 3)), 0.1, device=device).shape == (0, 2)
    assert find_contacts(a, a + 5, 0.1, device=device).shape == (0, 2)
    with pytest.raises(ValueError, match="radius"):
        find_contacts(a, a, 0.0)
    with pytest.raises(ValueError, match="voxel_size"):
        find_contacts(a, a, 0.1, voxel_size=0.05)
    with pytest.raises(ValueError, match="mode"):
        find_contacts(a, a, 0.1, mode="grid")
    with pytest.raises(ValueError, match="points_a"):
        find_contacts(np.zeros((3, 2)), a, 0.1)
    with pytest.raises(ValueError, match="roi"):
        find_contacts(a, a, 0.1, roi=([1, 1, 1], [0, 0, 0]))
    with pytest.raises(ValueError, match="voxel_budget"):
        find_contacts(np.random.default_rng(0).uniform(0, 100, (50, 3)), a, 0.01, mode="voxel", voxel_budget=10)


@pytest.mark.parametrize("per_voxel", [2, 90])
def test_nearest_partner_matches_brute_force(per_voxel, device):
    """Each B vertex's nearest A partner and its distance, also when more hits than
    the query's hit buffer holds (90 points per voxel) and for B points off the grid."""
    import warp as wp

    from voxcol.collision import VoxelData, VoxelDetector
    from voxcol.collision.initializer import grid_shape

    rng = np.random.default_rng(per_voxel)
    r = 2.0 ** -5
    side = 8 * r
    n = int(per_voxel * 8 ** 3)
    a = rng.uniform(0, side, (n, 3)).astype(np.float32)
    b = np.concatenate([rng.uniform(0, side, (300, 3)), rng.uniform(2 * side, 3 * side, (20, 3))]).astype(np.float32)
    dims, shift = grid_shape(np.full(3, side), r, r)
    data = VoxelData(dims, shift, r, n, device=device)
    all_a = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=device)
    all_b = wp.array(np.arange(len(b), dtype=np.int32), dtype=wp.int32, device=device)
    det = VoxelDetector(data, all_a, all_b, r, capacity=len(b) * n)
    det.detect(wp.array(a, dtype=wp.vec3, device=device), wp.array(b, dtype=wp.vec3, device=device))
    d = np.linalg.norm(a[None, :, :].astype(np.float64) - b[:, None, :], axis=2)
    want = np.where(d.min(axis=1) < r, d.argmin(axis=1), -1)
    assert np.array_equal(det.nearest(), want)
    assert (want[-20:] == -1).all() and (want >= 0).sum() > 250
    got_d = det.contacts.nearest_distance.numpy()[: len(b)]
    np.testing.assert_allclose(got_d[want >= 0], d.min(axis=1)[want >= 0], rtol=1e-5)
    assert np.all(got_d[want < 0] == -1.0)
    assert det.num_contacts == int((d < r).sum())
