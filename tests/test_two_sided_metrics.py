"""Two-sided penetration and the contact gap (voxcol.metrics.PairProbe): positive
controls at known depths and distances, and the bundled scene's rows, CSV and USD."""

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from pxr import Usd, UsdGeom

from voxcol.metrics import PairProbe, PenetrationProbe
from voxcol.runner import run_scene

H = 0.01  # [m] lattice spacing of the test blocks


def _fast_press():
    """test_run's coarse cylinder_press with the line rule it was measured with (the tests
    run in importlib mode: no sibling imports)."""
    spec = importlib.util.spec_from_file_location("_test_run", Path(__file__).with_name("test_run.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.FAST_PRESS_LINE


def vertex_at(body, point) -> int:
    """The body's vertex whose rest position is ``point`` (bodies renumber vertices)."""
    d = np.linalg.norm(body.rest_positions.numpy() - np.asarray(point), axis=1)
    i = int(np.argmin(d))
    assert d[i] < 1e-6, point  # float32 rest positions
    return i


def place(body, positions: np.ndarray) -> None:
    body.positions.assign(wp.array(positions.astype(np.float32), dtype=wp.vec3, device=body.device))


def forces_on(body, vertices) -> wp.array:
    """A contact force array with 1 N on ``vertices`` and 0 elsewhere."""
    f = np.zeros((body.num_vertices, 3), dtype=np.float32)
    f[list(vertices), 2] = 1.0
    return wp.array(f, dtype=wp.vec3, device=body.device)


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Exact distance [m] from each point (P, 3) to the nearest of the triangles
    (T, 3, 3), by brute force over all pairs (Ericson, Real-Time Collision Detection
    5.1.5: the closest point by the Voronoi region of the triangle it falls in)."""
    p = p[:, None, :].astype(np.float64)
    a, b, c = (tri[None, :, k, :].astype(np.float64) for k in range(3))
    ab, ac, ap = b - a, c - a, p - a
    dot = lambda u, v: np.einsum("...k,...k->...", u, v)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v_face, w_face = vb * denom, vc * denom
        w_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    q = a + ab * v_face[..., None] + ac * w_face[..., None]  # interior by default
    regions = [  # later entries win: vertex regions, then edges, in Ericson's order reversed
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * w_bc[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * w_ac[..., None]),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * w_ab[..., None]),
        ((d6 >= 0) & (d5 <= d6), c),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, point in regions:
        q = np.where(mask[..., None], point, q)
    return np.linalg.norm(p - q, axis=2).min(axis=1)


def test_brute_force_reference_is_exact_on_known_points():
    """The numpy reference itself against distances worked out by hand: face, edge
    and vertex regions of one triangle."""
    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    pts = np.array([[0.2, 0.2, 0.5], [0.5, -2.0, 0.0], [-3.0, -4.0, 0.0], [1.0, 1.0, 0.0], [2.0, 0.0, 1.0]])
    expect = [0.5, 2.0, 5.0, math.sqrt(0.5), math.sqrt(2.0)]
    assert point_triangle_distance(pts, tri) == pytest.approx(expect, abs=1e-12)  # float64 rounding only


def overlapping_blocks(block, device, drop):
    """A: 5x5x2 cells of 10 mm over [0, 50] x [0, 50] x [0, 20] mm; B: 2x2x1 cells
    over [15, 35] x [15, 35] mm in x, y, its bottom ``drop`` [m] below A's top."""
    a = block((5, 5, 2), H, name="a", device=device)
    b = block((2, 2, 1), H, origin=(0.015, 0.015, 0.02 - drop), name="b", device=device)
    return a, b


def test_penetration_both_ways_counts_and_depths(block, device):
    """B sunk 7 mm into A: B's 9 bottom vertices lie 7 mm under A's top face (A's sides
    are 15 mm away or more); A's 4 top vertices under B's footprint lie 3 mm under
    B's top face (B's sides 5 mm away). Nothing else is inside."""
    a, b = overlapping_blocks(block, device, drop=0.007)
    pair = PairProbe(a, b)
    row = pair.measure()
    depth_b = pair.b_in_a.depth.numpy()  # per B surface vertex
    depth_a = pair.a_in_b.depth.numpy()
    zb = b.positions.numpy()[b.surface_vertices_np, 2]
    xa = a.positions.numpy()[a.surface_vertices_np]
    under_b = (np.abs(xa[:, 2] - 0.02) < 1e-9) & np.all((xa[:, :2] > 0.015) & (xa[:, :2] < 0.035), axis=1)
    expect_b = np.where(np.isclose(zb, 0.013), 0.007, 0.0)
    expect_a = np.where(under_b, 0.003, 0.0)
    # float32 positions near 0.04 m: measured worst |error| 2.6e-9 m (the coordinates'
    # rounding); 1e-7 m leaves 40x that and is far below the 3 and 7 mm tested.
    assert depth_b == pytest.approx(expect_b, abs=1e-7)
    assert depth_a == pytest.approx(expect_a, abs=1e-7)
    assert (row["inside"], row["a_inside"]) == (9, 4)
    assert row["inside_fraction"] == 9 / len(b.surface_vertices_np)
    assert row["a_inside_fraction"] == 4 / len(a.surface_vertices_np)
    assert row["max_penetration_m"] == pytest.approx(0.007, abs=1e-7)
    assert row["a_max_penetration_m"] == pytest.approx(0.003, abs=1e-7)
    # The one-sided probe the bench uses reports B in A alike.
    assert PenetrationProbe(a, b).measure() == (row["inside"], row["inside_fraction"], row["max_penetration_m"])


def test_a_single_vertex_pushed_in_is_counted_at_its_depth(block, device):
    """Apart (B 2 mm above A), then one B vertex moved 0.4 mm under A's top, one A
    vertex 1.5 mm into B (B's bottom is flat around it): one each, at those depths."""
    a, b = overlapping_blocks(block, device, drop=-0.002)
    assert PairProbe(a, b).measure()["inside"] == 0  # the control: apart, nothing inside
    xb = b.positions.numpy()
    jb = vertex_at(b, (0.015, 0.015, 0.022))
    xb[jb] = (0.016, 0.016, 0.0196)
    place(b, xb)
    xa = a.positions.numpy()
    ja = vertex_at(a, (0.03, 0.03, 0.02))
    xa[ja] = (0.03, 0.03, 0.0235)
    place(a, xa)
    row = PairProbe(a, b).measure()
    assert (row["inside"], row["a_inside"]) == (1, 1)
    # Tolerance as above (measured worst |error| 1.2e-9 m).
    assert row["max_penetration_m"] == pytest.approx(0.0004, abs=1e-7)
    assert row["a_max_penetration_m"] == pytest.approx(0.0015, abs=1e-7)


def rotated_block_above(block, device, gap, angle):
    """A as above; B's 2x2x1 cells turned by ``angle`` [rad] about the x axis through
    its bottom centre, which is moved to ``gap`` [m] above A's top face (the probe
    reads current positions only)."""
    a, b = overlapping_blocks(block, device, drop=0.0)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    pivot = np.array([0.025, 0.025, 0.02])
    origin = pivot + (0.0, 0.0, gap)
    place(b, (b.rest_positions.numpy().astype(np.float64) - pivot) @ rot.T + origin)
    return a, b, rot, origin


def test_gap_to_a_flat_surface(block, device):
    """B tilted 0.05 rad, 1 mm above A: each of B's bottom vertices is its height above
    A's top plane away from A; each of A's 4 top vertices under B is its distance to
    B's bottom plane away from B (both feet fall inside the faces)."""
    a, b, rot, origin = rotated_block_above(block, device, gap=0.001, angle=0.05)
    xb, xa = b.positions.numpy().astype(np.float64), a.positions.numpy().astype(np.float64)
    bottom_b = list(np.flatnonzero(np.abs((xb - origin) @ rot[:, 2]) < 1e-6))  # float32 rounding: ~4e-9 m
    under_b = [i for i in a.surface_vertices_np if abs(xa[i, 2] - 0.02) < 1e-9
               and np.all((xa[i, :2] > 0.016) & (xa[i, :2] < 0.034))]
    assert (len(bottom_b), len(under_b)) == (9, 4)
    expect = np.concatenate([xb[bottom_b, 2] - 0.02, np.abs((xa[under_b] - origin) @ rot[:, 2])])
    assert expect.min() > 0.0002 and expect.max() - expect.min() > 0.0009  # the tilt spreads them

    pair = PairProbe(a, b)
    row = pair.measure(forces_on(a, under_b), forces_on(b, bottom_b))
    gaps = np.concatenate([pair.b_in_a.probe(forces_on(b, bottom_b))[1], pair.a_in_b.probe(forces_on(a, under_b))[1]])
    # float32 positions: measured worst |error| 4.5e-10 m; 1e-7 m is 0.02 % of the
    # smallest gap (0.5 mm).
    assert np.sort(gaps) == pytest.approx(np.sort(expect), abs=1e-7)
    assert row["contacting_vertices"] == 13
    assert row["gap_median_m"] == pytest.approx(np.median(expect), abs=1e-7)
    assert row["gap_p95_m"] == pytest.approx(np.percentile(expect, 95.0), abs=1e-7)
    assert row["b_gap_median_m"] == pytest.approx(np.median(expect[:9]), abs=1e-7)  # B's 9 bottom vertices
    assert row["a_gap_p95_m"] == pytest.approx(np.percentile(expect[9:], 95.0), abs=1e-7)
    assert (row["inside"], row["a_inside"]) == (0, 0)


def test_two_selections_from_one_query_match_two_probes(block, device):
    """``probe_two`` (one query pass, the row's force and own-contact selections) gives
    exactly what two ``probe`` calls give: the same depths and, for each selection, the
    same gaps in the same order. The selections differ (B's bottom vertices against two
    of them), so a swapped or shared output fails."""
    a, b, rot, origin = rotated_block_above(block, device, gap=0.001, angle=0.05)
    xb = b.positions.numpy().astype(np.float64)
    bottom_b = list(np.flatnonzero(np.abs((xb - origin) @ rot[:, 2]) < 1e-6))
    assert len(bottom_b) == 9
    probe = PenetrationProbe(a, b)
    f_all, f_two = forces_on(b, bottom_b), forces_on(b, bottom_b[:2])
    depth, gaps, other = (np.array(v) for v in probe.probe_two(f_all, f_two))
    depth_1, gaps_1 = (np.array(v) for v in probe.probe(f_all))
    gaps_2 = probe.probe(f_two)[1]
    assert (len(gaps), len(other)) == (9, 2)
    assert np.array_equal(depth, depth_1) and np.array_equal(gaps, gaps_1) and np.array_equal(other, gaps_2)


def cylinder_sector(block, device, r0=0.02, h=0.005, dtheta=0.15):
    """2 x 6 x 2 cells bent into a thick cylindrical shell: radii r0 .. r0 + 2h [m],
    angles 0 .. 6 dtheta [rad], heights 0 .. 2h (its positions; the rest shape stays a
    block). (r, angle, z) is right-handed like (i, j, k), so the faces still point out;
    the outer faces are planar rectangles, chords of the cylinder of radius r0 + 2h."""
    body = block((2, 6, 2), 1.0, name="a", device=device)
    ijk = np.rint(body.rest_positions.numpy()).astype(np.float64)
    r, t = r0 + ijk[:, 0] * h, ijk[:, 1] * dtheta
    place(body, np.stack([r * np.cos(t), r * np.sin(t), ijk[:, 2] * h], axis=1))
    return body, r0 + 2 * h, dtheta, h


def test_gap_to_a_curved_surface(block, device):
    """Points on the radial line through outer vertices of a cylindrical shell are
    |p| - R from it (the vertex is the closest point: the radial direction lies between
    the two faces' normals, and the body lies inside the convex prism the outer faces
    bound); points on the normal through an outer face's centre are their offset from
    it. Both placed as B vertices carrying force."""
    a, radius, dtheta, h = cylinder_sector(block, device)
    b = block((3, 3, 1), H, origin=(0.2, 0.2, 0.2), name="b", device=device)  # far off: only placed vertices count
    points, expect = [], []
    for j, d in zip(range(1, 6), (0.0001, 0.0004, 0.001, 0.002, 0.003)):  # radial, from outer vertices at mid height
        t = j * dtheta
        points.append(((radius + d) * math.cos(t), (radius + d) * math.sin(t), h))
        expect.append(d)
    for j, k, d in ((0, 0, 0.0002), (2, 1, 0.0007), (5, 0, 0.0015), (3, 1, 0.0025)):  # face centres, along the normal
        t = (j + 0.5) * dtheta
        chord = radius * math.cos(0.5 * dtheta)  # the face's distance from the axis
        points.append(((chord + d) * math.cos(t), (chord + d) * math.sin(t), (k + 0.5) * h))
        expect.append(d)
    expect = np.array(expect)
    xb = b.positions.numpy()
    chosen = b.surface_vertices_np[:len(points)]
    xb[chosen] = points
    place(b, xb)
    probe = PenetrationProbe(a, b)
    probe.probe(forces_on(b, chosen))
    local = {int(v): k for k, v in enumerate(b.surface_vertices_np)}
    gaps = probe.gap.numpy()[[local[int(v)] for v in chosen]]
    # float32 positions near 0.03 m: measured worst |error| 1.4e-9 m; 1e-7 m is 0.1 %
    # of the smallest distance (0.1 mm).
    assert gaps == pytest.approx(expect, abs=1e-7)
    # The radial points are also their distance to the true cylinder (vertices lie on it;
    # float64 rounding only, measured 2.6e-18 m).
    assert np.hypot(*np.array(points)[:5, :2].T) - radius == pytest.approx(expect[:5], abs=1e-12)
    tri = a.positions.numpy()[a.surface_triangles_np]
    # The numpy reference on the float32 triangles agrees (measured 1.2e-9 m).
    assert point_triangle_distance(np.array(points), tri) == pytest.approx(expect, abs=1e-7)
    row = PairProbe(a, b).measure(None, forces_on(b, chosen))
    assert row["contacting_vertices"] == len(points)
    assert row["gap_median_m"] == pytest.approx(np.median(expect), abs=1e-7)
    assert row["gap_p95_m"] == pytest.approx(np.percentile(expect, 95.0), abs=1e-7)


def test_no_contact_reports_nan_gap(block, device):
    """No vertex carries force: "no contact" is 0 contacting vertices and NaN gaps
    (neither 0, which would read as touching, nor a made-up distance)."""
    a, b, _, _ = rotated_block_above(block, device, gap=0.001, angle=0.0)
    row = PairProbe(a, b).measure(forces_on(a, []), forces_on(b, []))
    assert row["contacting_vertices"] == 0
    assert all(math.isnan(row[k]) for k in ("gap_median_m", "gap_p95_m", "b_gap_median_m", "a_gap_p95_m"))
    assert PairProbe(a, b).measure() == pytest.approx(row, nan_ok=True)  # no forces given: the same


@pytest.fixture(scope="module")
def press(tmp_path_factory):
    out = tmp_path_factory.mktemp("press2")
    result = run_scene("cylinder_press", usd=out / "press.usda", frames=5, overrides=_fast_press())
    return result, Usd.Stage.Open(str(out / "press.usda"))


NEW_KEYS = ("a_inside", "a_inside_fraction", "a_max_penetration_m", "contacting_vertices", "gap_median_m", "gap_p95_m",
            "b_gap_median_m", "b_gap_p95_m", "a_gap_median_m", "a_gap_p95_m", "own_contacting_vertices",
            "own_gap_median_m", "own_gap_p95_m", "b_own_gap_median_m", "b_own_gap_p95_m", "a_own_gap_median_m",
            "a_own_gap_p95_m")


def test_scene_rows_and_csv_carry_both_sides_and_the_gap(press):
    result, _ = press
    for row in result.metrics:
        for key in NEW_KEYS + ("inside", "inside_fraction", "max_penetration_m"):
            assert f"press.{key}" in row, key
    with open(result.metrics_path, newline="") as f:
        parsed = [{k: float(v) for k, v in r.items() if k.startswith("press.")} for r in csv.DictReader(f)]
    assert len(parsed) == len(result.metrics)
    # Frame 1: the indenter still 5 mm above the skin (radius 5 mm): no contact, NaN gap.
    assert parsed[0]["press.contacting_vertices"] == 0 and math.isnan(parsed[0]["press.gap_median_m"])
    assert parsed[-1]["press.contacting_vertices"] > 0 and parsed[-1]["press.gap_median_m"] > 0.0
    text = result.summary()
    assert "of tissue's surface inside" in text and "of indenter's surface inside" in text
    assert "contact gap   press: over the 4 frames in contact" in text  # frames 2..5
    assert "tissue's vertices: median" in text and "indenter's vertices: median" in text
    assert "vertices within the contact band by their own query:" in text and "vertices carrying contact force:" in text
    # The line rule's own contacts are B's vertices with a partner within r, exactly the
    # tissue vertices it pushes: the own-query gap is the tissue's force-carrying gap.
    for row in result.metrics:
        for stat in ("median", "p95"):
            own, b = row[f"press.own_gap_{stat}_m"], row[f"press.b_gap_{stat}_m"]
            assert (math.isnan(own) and math.isnan(b)) or own == b, row["frame"]
        assert math.isnan(row["press.a_own_gap_median_m"])  # A's vertices only take reactions


def test_scene_pressure_on_both_bodies_and_gap_from_the_usd(press):
    """Read back with pxr: both bodies carry contact pressure once in contact; the
    vertices with pressure are the contacting vertices, and their distances to the
    other body's triangles (numpy brute force on the USD's own points) give the
    row's median and p95; all frames' distances pooled give the run's (``run_gaps``,
    the summary's first figures)."""
    result, stage = press
    meshes = {name: UsdGeom.Mesh.Get(stage, f"/World/{name}") for name in ("indenter", "tissue")}
    tris = {n: np.array(m.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3) for n, m in meshes.items()}
    touching = 0
    pooled = {"": [], "b_": [], "a_": []}
    for row in result.metrics:
        t = row["frame"]
        pts = {n: np.array(m.GetPointsAttr().Get(t), dtype=np.float64) for n, m in meshes.items()}
        pressure = {n: np.array(UsdGeom.PrimvarsAPI(m).GetPrimvar("contactPressure").Get(t)) for n, m in meshes.items()}
        on = {n: pressure[n] > 0.0 for n in meshes}
        assert int(on["indenter"].sum() + on["tissue"].sum()) == row["press.contacting_vertices"], t
        if row["press.contacting_vertices"] == 0:
            continue
        touching += 1
        assert on["indenter"].any() and on["tissue"].any(), t  # both bodies keep their pressure
        gaps_b = point_triangle_distance(pts["tissue"][on["tissue"]], pts["indenter"][tris["indenter"]])
        gaps_a = point_triangle_distance(pts["indenter"][on["indenter"]], pts["tissue"][tris["tissue"]])
        for side, gaps in (("", np.concatenate([gaps_b, gaps_a])), ("b_", gaps_b), ("a_", gaps_a)):
            # Same float32 points on both sides: measured worst difference 2.8e-10 m;
            # 1e-7 m is 0.002 % of the 5 mm gaps.
            assert row[f"press.{side}gap_median_m"] == pytest.approx(np.median(gaps), abs=1e-7), (t, side)
            assert row[f"press.{side}gap_p95_m"] == pytest.approx(np.percentile(gaps, 95.0), abs=1e-7), (t, side)
            pooled[side].append(gaps)
    assert touching >= 3  # frames 2..5 press (measured: 4)
    for side, parts in pooled.items():
        gaps = np.concatenate(parts)
        median, p95 = result.run_gaps["press"][side]
        assert median == pytest.approx(np.median(gaps), abs=1e-7), side
        assert p95 == pytest.approx(np.percentile(gaps, 95.0), abs=1e-7), side
        # pooled, not the median of the frames' figures (they differ here: a positive
        # control that the pooling is what is tested)
        frames_p95 = np.median([np.percentile(g, 95.0) for g in parts])
        assert abs(p95 - frames_p95) > 1e-6, side
    text = result.summary()
    assert f"median {result.run_gaps['press'][''][0] * 1e3:.3f} mm, p95 {result.run_gaps['press'][''][1] * 1e3:.3f} mm; frames' median" in text


def test_summary_says_no_contact(tmp_path):
    """Frame 1 of the coarse press has no contact: the summary says so instead of a gap."""
    result = run_scene("cylinder_press", usd=tmp_path / "one.usdc", frames=1, overrides=_fast_press())
    assert result.metrics[0]["press.contacting_vertices"] == 0
    assert "contact gap   press: no contact in any frame" in result.summary()
