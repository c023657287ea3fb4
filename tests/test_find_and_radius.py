"""ContactFinder / find_contacts and the vertex-triangle finder against numpy brute force;
the radius the vertex rules need, from body A's measured faces, in the scene and the API."""

import math

import numpy as np
import pytest
import warp as wp

import voxcol
from voxcol import Collision, ContactFinder, Material, TriangleContactFinder, find_contacts, find_triangle_contacts
from voxcol.collision import voxel_size_for
from voxcol.collision.face_size import face_reach, largest_face_reach, surface_faces
from voxcol.scene import load_scene
from voxcol.schema import SceneError


# -- points against points ---------------------------------------------------------
def _brute_pairs(a, b, r):
    """Rows (i, j), |a_i - b_j| < r in float32 inputs, sorted; and the pairs within
    1e-5 r of r, whose float32 outcome may go either way."""
    a64 = np.asarray(a, np.float32).astype(np.float64)
    b64 = np.asarray(b, np.float32).astype(np.float64)
    d = np.linalg.norm(a64[:, None, :] - b64[None, :, :], axis=2)
    rows = np.argwhere(d < r).astype(np.int64).reshape(-1, 2)  # argwhere is row-major: sorted
    # float32 distances of coordinates ~1 differ from float64 by ~1e-7 relative: 1e-5 is wide
    ambiguous = {tuple(p) for p in np.argwhere(np.abs(d - r) <= 1e-5 * r).tolist()}
    return rows, ambiguous, d


def _assert_pairs(got, a, b, r, distances=None):
    want, ambiguous, d = _brute_pairs(a, b, r)
    assert got.dtype == np.int64 and got.shape[1] == 2
    assert np.array_equal(got, got[np.lexsort((got[:, 1], got[:, 0]))])  # sorted by A, then B
    assert len(got) == len({tuple(p) for p in got.tolist()})
    assert {tuple(p) for p in got.tolist()} - ambiguous == {tuple(p) for p in want.tolist()} - ambiguous
    if distances is not None and len(got):
        # float32 |x_b - x_a| of float32 inputs: measured error < 2e-7 relative
        np.testing.assert_allclose(distances, d[got[:, 0], got[:, 1]], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_finder_matches_brute_force_random_and_clustered(seed, device):
    rng = np.random.default_rng(seed)
    if seed % 2:  # clusters: a few dense balls, many pairs per point, big and empty voxels
        centres = rng.uniform(-1, 1, (3, 3))
        a = centres[rng.integers(0, 3, 600)] + rng.normal(0, 0.03, (600, 3))
        b = centres[rng.integers(0, 3, 500)] + rng.normal(0, 0.03, (500, 3))
        r = 0.02
    else:
        a = rng.uniform(-1, 1, (int(rng.integers(1, 900)), 3))
        b = rng.uniform(-1, 1, (int(rng.integers(1, 900)), 3))
        r = float(rng.uniform(0.05, 0.3))
    finder = ContactFinder(r, device=device)
    pairs, dist = finder.find(a, b, as_numpy=True)
    _assert_pairs(pairs, a, b, r, dist)
    assert len(pairs) > 0
    np.testing.assert_array_equal(find_contacts(a, b, r, device=device), pairs)
    # Warp arrays in, device arrays out: the same rows
    wa = wp.array(a.astype(np.float32), dtype=wp.vec3, device=device)
    wb = wp.array(b.astype(np.float32), dtype=wp.vec3, device=device)
    dp, dd = finder.find(wa, wb)
    assert isinstance(dp, wp.array) and dp.dtype == wp.vec2i and dp.device == wp.get_device(device)
    np.testing.assert_array_equal(dp.numpy().astype(np.int64).reshape(-1, 2), pairs)
    np.testing.assert_array_equal(dd.numpy(), dist.astype(np.float32))


def test_finder_on_voxel_faces_and_empty_sets(device):
    """Lattice points on exact multiples of the (power-of-two) voxel and partners just
    inside and outside r across every voxel face; then the empty cases."""
    r = 0.25
    v = voxel_size_for(r)
    g = np.arange(-4, 5) * v
    a = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    b = np.concatenate([a + [0.2, 0, 0], a + [0, 0, 0.26], a + [0, -0.249, 0], a + [0, v, 0]])
    finder = ContactFinder(r, device=device)
    pairs, dist = finder.find(a, b, as_numpy=True)
    _assert_pairs(pairs, a, b, r, dist)
    assert len(pairs) >= 2 * len(a)
    for empty_a, empty_b in ((np.zeros((0, 3)), a), (a, np.zeros((0, 3)))):
        p, d = finder.find(empty_a, empty_b, as_numpy=True)
        assert p.shape == (0, 2) and d.shape == (0,)
        assert finder.count == 0
    p, _ = finder.find(a, a + 100.0, as_numpy=True)  # no pair at all: a positive control above
    assert p.shape == (0, 2)


def test_finder_reuse_grows_its_buffers_exactly(device):
    """Repeated calls on growing inputs, up to every point in one voxel (N*M pairs):
    each call's output is exact, with no re-detection (the buffers grow in place)."""
    rng = np.random.default_rng(11)
    finder = ContactFinder(0.2, device=device)
    for n, side in ((50, 2.0), (300, 0.5), (400, 0.1), (60, 2.0)):
        a = rng.uniform(0, side, (n, 3))
        b = rng.uniform(0, side, (n + 7, 3))
        pairs, dist = finder.find(a, b, as_numpy=True)
        _assert_pairs(pairs, a, b, 0.2, dist)
        assert finder.count == len(pairs)
    assert len(finder.find(rng.uniform(0, 0.1, (400, 3)), rng.uniform(0, 0.1, (300, 3)))[0]) == 400 * 300


def test_finder_subsets_and_voxel_mode(device):
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 1, (400, 3))
    b = rng.uniform(0, 1, (300, 3))
    ia = np.flatnonzero(a[:, 0] < 0.6)
    ib = np.flatnonzero(b[:, 1] > 0.3)
    pairs, _ = ContactFinder(0.1, device=device).find(a, b, indices_a=ia, indices_b=ib, as_numpy=True)
    sub, _, _ = _brute_pairs(a[ia], b[ib], 0.1)
    np.testing.assert_array_equal(pairs, np.stack([ia[sub[:, 0]], ib[sub[:, 1]]], axis=1))
    # voxel mode through the finder: one row per colliding B point, sorted by A, then B
    vf = ContactFinder(0.1, mode="voxel", device=device)
    rows, dist = vf.find(a, b, as_numpy=True)
    np.testing.assert_array_equal(rows, find_contacts(a, b, 0.1, mode="voxel", device=device))
    assert np.array_equal(rows, rows[np.lexsort((rows[:, 1], rows[:, 0]))]) and len(np.unique(rows[:, 1])) == len(rows)
    d = np.linalg.norm(a[rows[:, 0]].astype(np.float32).astype(float) - b[rows[:, 1]].astype(np.float32), axis=1)
    np.testing.assert_allclose(dist, d, rtol=1e-5)  # float32 distance: measured < 2e-7 relative
    with pytest.raises(ValueError, match="indices_a"):
        ContactFinder(0.1, device=device).find(a, b, indices_a=[0, 400])
    with pytest.raises(ValueError, match="points_b"):
        ContactFinder(0.1, device=device).find(a, np.zeros((3, 2)))


# -- points against triangles ------------------------------------------------------
def _point_triangle_distance(p, a, b, c):
    """Exact distance (float64) of points p (N, 3) to triangles (T, 3, 3): (N, T),
    by minimising over the face (when the projection is inside) and the three edges."""
    p = p[:, None, :]
    a, b, c = a[None], b[None], c[None]
    n = np.cross(b - a, c - a)
    nn = np.einsum("...i,...i", n, n)
    w = p - a
    # barycentric of the projection on the plane
    s = np.einsum("...i,...i", np.cross(w, c - a), n) / nn
    t = np.einsum("...i,...i", np.cross(b - a, w), n) / nn
    inside = (s >= 0) & (t >= 0) & (s + t <= 1)
    plane = np.abs(np.einsum("...i,...i", w, n)) / np.sqrt(nn)

    def seg(x, y):
        e = y - x
        u = np.clip(np.einsum("...i,...i", p - x, e) / np.einsum("...i,...i", e, e), 0.0, 1.0)
        return np.linalg.norm(p - (x + u[..., None] * e), axis=-1)

    edges = np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(c, a))
    return np.where(inside, plane, edges)


def _assert_triangle_rows(rows, dist, points, vertices, triangles, band):
    x = np.asarray(points, np.float32).astype(np.float64)
    v = np.asarray(vertices, np.float32).astype(np.float64)
    tri = v[np.asarray(triangles)]
    d = _point_triangle_distance(x, tri[:, 0], tri[:, 1], tri[:, 2])
    want = np.argwhere(d < band)
    # float32 closest points of coordinates ~0.1 m: measured error < 1e-8 m; 1e-6 band is wide
    ambiguous = {tuple(q) for q in np.argwhere(np.abs(d - band) <= 1e-6 * max(band, 1e-3)).tolist()}
    assert np.array_equal(rows, rows[np.lexsort((rows[:, 1], rows[:, 0]))])
    assert {tuple(q) for q in rows.tolist()} - ambiguous == {tuple(q) for q in want.tolist()} - ambiguous
    if len(rows):
        np.testing.assert_allclose(dist, d[rows[:, 0], rows[:, 1]], rtol=1e-4, atol=1e-7)  # see above
    return d


@pytest.mark.parametrize("seed", range(4))
def test_vertex_triangle_random_mesh(seed, device):
    rng = np.random.default_rng(40 + seed)
    vertices = rng.uniform(0, 0.1, (120, 3))
    triangles = rng.integers(0, 120, (200, 3))
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
                          & (triangles[:, 0] != triangles[:, 2])]
    # large triangles (up to the whole box) against a band of a few mm
    points = rng.uniform(-0.01, 0.11, (700, 3))
    band = float(rng.uniform(0.001, 0.01))
    rows, dist = find_triangle_contacts(points, vertices, triangles, band, device=device)
    _assert_triangle_rows(rows, dist, points, vertices, triangles, band)
    assert len(rows) > 50


def test_vertex_triangle_stretched_lattice_and_voxel_faces(block, device):
    """A lattice surface (split hex faces), stretched 2x along x after the finder has
    been used on it at rest: triangle sizes come from the current positions, so the
    reused finder stays complete. Points sit on exact voxel multiples and over face
    centres, vertices and edges, at distances across the band."""
    h = 0.01
    body = block((4, 3, 2), h, Material(), device=device)
    x = body.positions_np().astype(np.float64)
    tris = body.surface_triangles_np
    band = 0.004
    rng = np.random.default_rng(3)
    finder = TriangleContactFinder(band, device=device)
    for stretch in (1.0, 2.0):
        xs = x * np.array([stretch, 1.0, 1.0])
        centres = xs[surface_faces(body)].mean(axis=1)
        normal_offsets = rng.uniform(-1.5 * band, 1.5 * band, (len(centres), 1)) * np.array([[0.0, 0.0, 1.0]])
        points = np.concatenate([centres + normal_offsets, xs + rng.normal(0, band, xs.shape)])
        finder.find(points, xs, tris)  # sizes the grid (it depends on the mesh only)
        ijk = np.stack(np.meshgrid(*(np.arange(n + 1) for n in finder.dims), indexing="ij"), -1).reshape(-1, 3)
        on_faces = finder.anchor + (ijk - np.asarray(finder.shift)) * finder.voxel_size
        points = np.concatenate([points, on_faces])
        rows, dist = finder.find(points, xs, tris, as_numpy=True)
        d = _assert_triangle_rows(rows, dist, points, xs, tris, band)
        assert len(rows) > len(centres)
        # every point's nearest triangle distance equals wp.Mesh's closest-point query
        mesh = wp.Mesh(points=wp.array(xs.astype(np.float32), dtype=wp.vec3, device=device),
                       indices=wp.array(tris.astype(np.int32).ravel(), dtype=wp.int32, device=device))
        near = _mesh_distance(mesh, points.astype(np.float32), band, device)
        have = np.full(len(points), np.inf)
        np.minimum.at(have, rows[:, 0], dist)
        sure = np.abs(d.min(axis=1) - band) > 1e-6
        np.testing.assert_allclose(np.where(np.isinf(have), -1, have)[sure], near[sure], rtol=1e-4, atol=1e-7)


@wp.kernel
def _closest(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), band: float, out: wp.array(dtype=float)):
    t = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[t], band)
    out[t] = -1.0
    if q.result:
        d = wp.length(points[t] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if d < band:
            out[t] = d


def _mesh_distance(mesh, points, band, device):
    out = wp.empty(len(points), dtype=float, device=device)
    wp.launch(_closest, dim=len(points), inputs=[mesh.id, wp.array(points, dtype=wp.vec3, device=device), band, out],
              device=device)
    return out.numpy().astype(np.float64)


def test_vertex_triangle_empty_and_validation(device):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    t = np.array([[0, 1, 2]])
    rows, dist = find_triangle_contacts(np.zeros((0, 3)), v, t, 0.1, device=device)
    assert rows.shape == (0, 2) and dist.shape == (0,)
    rows, _ = find_triangle_contacts(np.array([[0.2, 0.2, 5.0]]), v, t, 0.1, device=device)
    assert rows.shape == (0, 2)
    rows, dist = find_triangle_contacts(np.array([[0.2, 0.2, 0.05]]), v, t, 0.1, device=device)
    assert rows.tolist() == [[0, 0]] and abs(dist[0] - 0.05) < 1e-7  # positive control
    with pytest.raises(ValueError, match="band"):
        find_triangle_contacts(v, v, t, 0.0)
    with pytest.raises(ValueError, match="triangles"):
        find_triangle_contacts(v, v, [[0, 1, 3]], 0.1)


# -- the radius the vertex rules need ------------------------------------------------
def test_face_reach_of_a_regular_lattice(block):
    """On a regular lattice the faces are squares of side h: rho = h/sqrt 2 exactly
    (float32 positions: measured within 1e-9 relative)."""
    h = 0.004
    body = block((3, 2, 2), h, Material())
    faces = surface_faces(body)
    assert faces.shape == (2 * (3 * 2 + 3 * 2 + 2 * 2), 4)
    np.testing.assert_allclose(face_reach(body.positions_np(), faces), h / math.sqrt(2.0), rtol=1e-6)
    stretched = body.positions_np() * np.array([2.0, 1.0, 1.0])
    assert largest_face_reach(body, stretched) == pytest.approx(math.sqrt(5.0) * h / 2.0, rel=1e-6)


def _slab_pair(h, device, gap_over_face_centres=0.2):
    """A slab A of spacing h and a block B above it whose bottom vertices sit over A's
    face centres (offset by h/2 in x and y), ``gap`` h above A's top."""
    a = voxcol.lattice.slab((8 * h, 8 * h, 2 * h), h, Material(), name="slab", device=device)
    b = voxcol.lattice.slab((4 * h, 4 * h, 2 * h), h, Material(), fix_bottom=False, name="block",
                            center=(0.5 * h, 0.5 * h, (2.0 + gap_over_face_centres) * h), device=device)
    return a, b


def test_radius_refused_below_the_measured_face_in_the_api(device):
    h = 0.004
    a, b = _slab_pair(h, device)
    # the slip-through case: "line" at r = 0.72 h passes r >= h/sqrt 2 but not r >= h
    with pytest.raises(ValueError, match=r"radius 0\.00288 m .*'line'.*0\.00282843 m from a corner.*0\.004 m"):
        Collision(a, b, 0.72 * h, stiffness=100.0, eliminator="line")
    Collision(a, b, h, stiffness=100.0, eliminator="line")  # r = h, the square face's size
    Collision(a, b, 0.72 * h, stiffness=100.0, eliminator="line", check_radius=False)  # opt-out
    Collision(a, b, 0.72 * h, stiffness=100.0, eliminator="plane3")  # the plane rules need r >= rho only
    with pytest.raises(ValueError, match="'normal'"):
        Collision(a, b, 0.70 * h, stiffness=100.0, eliminator="normal")
    Collision(a, b, 0.5 * h, stiffness=100.0, mode="voxel")  # pairs by voxel, no distance bound
    # a stretched A: the measured faces, not the spacing, set the bound
    x = a.positions_np()
    a.positions.assign((x * np.array([2.0, 1.0, 1.0])).astype(np.float32))
    with pytest.raises(ValueError, match="line"):
        Collision(a, b, 1.2 * h, stiffness=100.0, eliminator="line")
    Collision(a, b, math.sqrt(2.5) * h * 1.001, stiffness=100.0, eliminator="line")  # sqrt(2) * sqrt(5)/2 h
    with pytest.raises(ValueError, match="check_radius"):
        Collision(a, b, h, stiffness=100.0, check_radius=1)


def test_line_rule_holds_nothing_at_a_face_centre_below_the_bound(device):
    """Why the bound: the normal force the "line" rule can give a B vertex over a face
    centre of A (h/sqrt 2 from four corners), at the best height, is ~0.5 k h at
    r = h and ~100x less at r = 0.72 h, which the old h/sqrt 2 check accepted."""
    h = 0.004
    k = 100.0
    a, _ = _slab_pair(h, device)
    top = a.positions_np()[:, 2].max()
    best = {}
    for r in (0.72 * h, h):
        pts = np.array([[0.5 * h, 0.5 * h, top + z] for z in np.linspace(0.0, 0.8 * h, 41)])
        pairs, dist = ContactFinder(r, device=device).find(a.positions_np(), pts, as_numpy=True)
        xa = a.positions_np()[pairs[:, 0]]
        dz = pts[pairs[:, 1], 2] - xa[:, 2]
        fz = np.zeros(len(pts))
        np.add.at(fz, pairs[:, 1], k * (r - dist) * dz / dist)  # the line rule's normal component
        best[r] = fz.max()
    assert best[h] > 0.3 * k * h  # measured 0.375 k h
    assert best[0.72 * h] < 0.02 * best[h]  # measured 0.0038 k h, 1.0 % of it


def test_scene_refuses_a_radius_below_the_measured_face():
    """cylinder_press with its former line rule (its mapped indenter's largest faces
    need 3.04 mm for "line" against its 2.5 mm): with the check on, the loader refuses
    it, naming the numbers; implant_inflate's former plane3 at 6 mm passes its shell's
    measured 4.88 mm (4.68 mm before the shell was shaped by its projection, issue 15:
    wider and flatter at 180 ml, so larger faces) and is refused at 4.5 mm."""
    from voxcol.bench.common import VERTEX_RULE

    with pytest.raises(SceneError, match=r"collisions\.press\.radius.*0\.0025 m.*0\.00214991 m.*0\.00304043 m"):
        load_scene("cylinder_press", [*VERTEX_RULE["cylinder_press"], "collisions.press.check_radius=true"]).build(
            device="cpu")
    with pytest.raises(SceneError, match=r"collisions\.pocket\.radius.*'plane3'.*0\.00488"):
        load_scene("implant_inflate", [*VERTEX_RULE["implant_inflate"], "collisions.pocket.radius=0.0045"]).build(
            device="cpu")
    world = load_scene("implant_inflate", VERTEX_RULE["implant_inflate"]).build(device="cpu")
    try:
        col = world.collisions["pocket"]
        assert col.radius >= largest_face_reach(col.body_a) > 1.15 * col.body_a.spacing / math.sqrt(2.0)
    finally:
        world.simulator.close()
