"""Lattices from closed surfaces (voxcol.mesh_lattice) against independent references:
the analytic sphere, the mesh's own divergence-theorem volume, numpy depths, pxr."""

import math

import numpy as np
import pytest
import trimesh

from voxcol import Material
from voxcol.hexmesh import hex_volumes
from voxcol.mesh_input import surface_from_arrays
from voxcol.mesh_lattice import Region, body_from_surface, cell_quality, feature_lines

SOFT = Material(youngs_modulus=1.0e4)
R = 0.03  # [m]


def _sphere(radius=R, subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return surface_from_arrays(m.vertices, m.faces, name="sphere")


def _hollow(outer=0.03, inner=0.022):
    o = trimesh.creation.icosphere(subdivisions=4, radius=outer)
    i = trimesh.creation.icosphere(subdivisions=4, radius=inner)
    return surface_from_arrays(np.vstack([o.vertices, i.vertices]),
                               np.vstack([o.faces, i.faces[:, ::-1] + len(o.vertices)]), name="hollow")


def test_cell_quality_sees_an_inverted_cell():
    # positive control of the inverted-cell count: a unit cube, then the same cube mirrored
    x = np.array([[(c & 1), (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=float)
    cell = np.arange(8)[None]
    assert cell_quality(x, cell, 1.0)[0] == pytest.approx(1.0)
    assert cell_quality(x * [1, 1, -1], cell, 1.0)[0] < 0.0


@pytest.mark.parametrize("spacing", [0.004, 0.003])
def test_sphere_volume_hausdorff_and_cells(spacing):
    s = _sphere()
    body = body_from_surface(s, spacing, SOFT, name="ball")
    r = body.mesh_report
    x = body.rest_positions.numpy().astype(np.float64)
    vol = hex_volumes(x, body.cells_np)
    # Volume: the cells' own sum against the mesh's divergence theorem (measured -1.10 %
    # at 4 mm, -0.52 % at 3 mm: the outer faces are chords of the sphere).
    assert abs(vol.sum() / s.volume - 1.0) < 0.02
    assert r.volume_lattice == pytest.approx(vol.sum(), rel=1e-12)
    # Hausdorff, body to surface, against the analytic sphere instead of the wp.Mesh
    # query: the body's outer vertices, edge midpoints and centroids (measured 0.054 h
    # and 0.041 h).
    t = body.outer_surface_triangles_np
    p = x[t]
    samples = np.concatenate([x[np.unique(t)], 0.5 * (p[:, 0] + p[:, 1]), p.mean(axis=1)])
    analytic = np.abs(np.linalg.norm(samples, axis=1) - R).max()
    assert analytic <= 0.15 * spacing + 2e-5  # + the icosphere's own chord depth (<= 20 um at R = 30 mm)
    assert r.hausdorff <= 0.15 * spacing
    assert r.inverted_cells == 0 and np.all(vol > 0.0)
    assert (cell_quality(x, body.cells_np, spacing) > 0.0).all()


def test_sphere_volume_converges():
    s = _sphere()
    errors = [abs(body_from_surface(s, h, SOFT, name="ball", embed=False).mesh_report.volume_error)
              for h in (0.006, 0.004, 0.003)]
    assert errors[0] > errors[1] > errors[2]  # measured 2.51 %, 1.10 %, 0.52 %


@pytest.mark.slow
@pytest.mark.parametrize("spacing", [0.002, 0.0016])
def test_thin_walled_shell(spacing):
    # A hollow ball with an 8 mm wall: 4 and 5 cells across it (measured -0.23 % and
    # 0.034 h at 2 mm).
    s = _hollow()
    r = body_from_surface(s, spacing, SOFT, name="hollow", embed=False).mesh_report
    assert abs(r.volume_error) < 0.02
    assert r.hausdorff <= 0.15 * spacing
    assert r.inverted_cells == 0


def test_layers_by_depth_and_regions():
    s = _sphere()
    skin = Material(youngs_modulus=5.0e4, name="skin")
    body = body_from_surface(s, 0.004, SOFT, layers=[(0.004, skin)], name="ball", embed=False,
                             regions={"low": Region("half_space", (0, 0, -0.0195), (0, 0, -1)),
                                      "box": Region("box", (-0.0105, -0.0105, -0.0105), (0.0105, 0.0105, 0.0105))})
    x = body.rest_positions.numpy().astype(np.float64)
    centre_depth = R - np.linalg.norm(x[body.cells_np].mean(axis=1), axis=1)  # analytic depth
    is_skin = body.cell_materials_np == 0
    # Away from the 4 mm boundary (where mesh and analytic depth differ by the icosphere's
    # chords) every cell has the layer of its analytic depth.
    clear = np.abs(centre_depth - 0.004) > 1e-4
    assert np.array_equal(is_skin[clear], centre_depth[clear] < 0.004)
    assert is_skin.any() and (~is_skin).any()
    assert np.array_equal(np.sort(body.vertex_sets["low"]), np.flatnonzero(x[:, 2] <= -0.0195))
    inside_box = np.flatnonzero(np.all(np.abs(x) <= 0.0105, axis=1))
    assert np.array_equal(np.sort(body.vertex_sets["box"]), inside_box) and len(inside_box)


def test_pocket_cut_and_shell_cavity():
    s = _sphere()
    centre, radius = np.array([0.0, 0.0, -0.01]), 0.012
    body = body_from_surface(s, 0.004, SOFT, pocket=lambda p: np.linalg.norm(p - centre, axis=1) < radius,
                             name="ball", embed=False)
    x = body.rest_positions.numpy().astype(np.float64)
    assert np.all(np.linalg.norm(x - centre, axis=1) >= radius - 1e-12)  # no vertex in the pocket
    assert len(body.vertex_sets["pocket"]) > 0
    shell = body_from_surface(s, 0.004, SOFT, shell_layers=1, name="shell", embed=False)
    from voxcol.body import signed_volume

    cavity = signed_volume(shell.rest_positions.numpy().astype(np.float64), shell.inner_surface_triangles_np)
    r = shell.mesh_report
    assert 0.0 < cavity < s.volume
    assert abs(r.volume_error) < 0.02  # cells plus cavity against the mesh


def test_usd_shows_the_imported_surface_moving_with_the_lattice(tmp_path):
    from pxr import Usd, UsdGeom

    from voxcol.usd_writer import UsdWriter

    s = _sphere(subdivisions=3)
    body = body_from_surface(s, 0.004, SOFT, name="ball")
    writer = UsdWriter(tmp_path / "ball.usda", [body], frame_rate=10.0)
    rest = body.rest_positions.numpy().astype(np.float64)
    shift = np.array([0.0, 0.0, 0.001])
    writer.write_frame(0, {"ball": rest})
    writer.write_frame(1, {"ball": rest + shift}, {"ball": np.full(body.num_vertices, 250.0)})
    writer.close()
    stage = Usd.Stage.Open(str(tmp_path / "ball.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ball_imported"))
    assert mesh, "the imported surface is written beside the lattice's"
    assert stage.GetPrimAtPath("/World/ball")
    assert np.array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), s.triangles)
    p0 = np.asarray(mesh.GetPointsAttr().Get(0), dtype=np.float64)
    p1 = np.asarray(mesh.GetPointsAttr().Get(1), dtype=np.float64)
    # At rest the embedded vertices are the user's own (float32 in the file).
    assert np.abs(p0 - s.vertices).max() < 1e-8
    # A rigid shift of the lattice moves them by the shift (trilinear weights sum to 1).
    assert np.abs(p1 - p0 - shift).max() < 1e-8
    pv = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    assert np.allclose(np.asarray(pv.GetPrimvar("displacement").Get(1)), shift, atol=1e-8)
    assert np.allclose(np.asarray(pv.GetPrimvar("contactPressure").Get(1)), 250.0, rtol=1e-6)


def test_usd_shows_where_the_imported_surface_is_not_the_lattice(tmp_path, triangle_distances):
    # fitDistance: each imported vertex's rest distance from the lattice's outer surface,
    # against a numpy brute force over every outer triangle. The control: a pocket cut
    # through the top of the sphere leaves the imported vertices over it unfollowed.
    from pxr import Usd, UsdGeom

    from voxcol.usd_writer import UsdWriter

    s, h = _sphere(subdivisions=3), 0.004
    centre, radius = np.array([0.0, 0.0, R]), 0.012

    def fit(**kw):
        body = body_from_surface(s, h, SOFT, name="ball", **kw)
        x = body.rest_positions.numpy().astype(np.float64)
        tri = x[body.outer_surface_triangles_np]
        ref = np.array([triangle_distances(v, tri).min() for v in s.vertices])
        return body, ref

    body, ref = fit()
    fit_distance = body.imported_surface.fit_distance
    assert np.abs(fit_distance - ref).max() < 1e-7  # measured 3.1e-9 m: the query's float32 about the box centre
    assert fit_distance.max() <= 0.15 * h  # measured 0.067 h, the body's Hausdorff distance
    # The report names where its Hausdorff distance is: a point on one surface that far from the other.
    r, at = body.mesh_report, np.asarray(body.mesh_report.hausdorff_at)
    x = body.rest_positions.numpy().astype(np.float64)
    off = [triangle_distances(at, x[body.outer_surface_triangles_np]).min(),
           triangle_distances(at, s.vertices[s.triangles]).min()]
    assert min(off) < 1e-9 and max(off) == pytest.approx(r.hausdorff, rel=1e-4)  # float32 queries
    assert "at ({:.1f}, {:.1f}, {:.1f}) mm".format(*(round(c, 1) + 0.0 for c in at * 1e3)) in r.line()
    writer = UsdWriter(tmp_path / "ball.usda", [body], frame_rate=10.0, meters_per_unit=0.001)
    writer.write_frame(0, {"ball": body.rest_positions.numpy()})
    writer.close()
    stage = Usd.Stage.Open(str(tmp_path / "ball.usda"))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/ball_imported")).GetPrimvar("fitDistance")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    assert np.allclose(np.asarray(pv.Get(), dtype=np.float64), fit_distance * 1e3, rtol=1e-6, atol=0.0)  # in mm
    assert not UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/ball")).HasPrimvar("fitDistance")

    cut, ref = fit(pocket=lambda p: np.linalg.norm(p - centre, axis=1) < radius)
    fit_distance = cut.imported_surface.fit_distance
    assert np.abs(fit_distance - ref).max() < 1e-7
    over = np.linalg.norm(s.vertices - centre, axis=1) < 0.5 * radius
    assert over.sum() >= 5 and fit_distance[over].min() > 1.5 * h  # measured 7 vertices, at least 2.17 h
    # Vertices over the pocket lie beyond their cells' trilinear reach, yet at rest the
    # USD shows them where the user put them, and a rigid shift moves them by the shift.
    im, x = cut.imported_surface, cut.rest_positions.numpy().astype(np.float64)
    reach = np.einsum("vc,vci->vi", im.weights, x[im.cell_corners])  # the trilinear map alone
    assert (np.linalg.norm(reach - s.vertices, axis=1) > 0.5 * h).sum() >= 5  # measured 23 vertices, up to 2.6 h
    assert np.abs(im.positions(x) - s.vertices).max() < 1e-8  # float32 rest positions
    shift = np.array([0.002, -0.001, 0.003])
    assert np.abs(im.positions(x + shift) - im.positions(x) - shift).max() < 1e-12


@pytest.mark.slow
def test_a_thin_part_keeps_its_core(monkeypatch):
    # A torus whose tube is 7 mm across (3.5 cells at 2 mm), tilted off the grid: a thin
    # part everywhere, where few cells have all 8 corners 0.2 h deep and those meet by
    # edges. Against the analytic torus.
    import voxcol.mesh_lattice as ml

    major, minor, h = 0.03, 0.0035, 0.002
    m = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=96, minor_sections=24)
    rot = trimesh.transformations.euler_matrix(math.radians(30), math.radians(20), 0)[:3, :3]
    s = surface_from_arrays(m.vertices @ rot.T, m.faces, name="torus")

    def off_torus(p):  # analytic distance [m] to the torus
        p = p @ rot
        return np.abs(np.hypot(np.hypot(p[:, 0], p[:, 1]) - major, p[:, 2]) - minor)

    def build():
        body = body_from_surface(s, h, SOFT, name="torus", embed=False)
        x = body.rest_positions.numpy().astype(np.float64)
        return body.mesh_report, off_torus(x[np.unique(body.outer_surface_triangles_np)]).max() / h

    r, worst = build()
    assert r.inverted_cells == 0
    assert abs(r.volume_error) < 0.1  # measured -6.87 %: a rod 3.5 h across is still coarse for the pillow
    assert r.hausdorff_mesh_to_body <= 0.5 * h  # measured 0.239 h (0.318 h before the smoothing's miss guard)
    assert worst <= 0.15  # the body's outer vertices, analytically (measured 0.067 h)
    # Positive control: without the thin parts' core (measured -28.2 %, mesh->body 0.776 h,
    # body->mesh 1.686 h; before the smoothing's miss guard -30.2 % and 1.05 h, and its
    # outer vertices 0.89 h off, where a neighbours' mean with no surface within h was
    # taken for a surface point: 0.024 h now)
    monkeypatch.setattr(ml, "THIN_BELOW", 0.0)
    r0, _ = build()
    assert abs(r0.volume_error) > 0.2 and r0.hausdorff_mesh_to_body > 0.5 * h and r0.hausdorff_body_to_mesh > h


@pytest.mark.slow
def test_a_rim_within_a_cell_or_two_is_followed():
    # The teardrop's rim turns within about two cells at 4 mm: closest points alone put
    # neighbouring outer vertices on its two flanks and the face between them spanned
    # it, 0.649 h off the surface (before _fit_rims); re-choosing those vertices'
    # points measured 0.215 h, then 0.174 h with the relaxed pillow, and with the
    # slides along the surface 0.105 h (0.174 h without them: the criterion fails).
    import os

    from voxcol.mesh_input import read_surface

    s = read_surface(os.path.join(os.path.dirname(__file__), "..", "scenes", "meshes", "teardrop_implant.ply"),
                     units="mm")
    r = body_from_surface(s, 0.004, SOFT, shell_layers=1, name="teardrop", embed=False).mesh_report
    assert r.hausdorff <= 0.15 * 0.004
    assert r.inverted_cells == 0
    assert abs(r.volume_error) < 0.02  # measured -0.71 %


@pytest.mark.slow
def test_the_bunny_builds_at_two_spacings():
    # Warp's own bunny.usd (a scan nobody here wrote), scaled to 200 mm across: its ears
    # are 5 mm thick by thinnest_part, so 2.5 mm is the coarsest spacing allowed. Before
    # _relax_pillow the builder refused it (4 780 pillow cells folded or flattened on
    # staircase risers under gently sloping parts).
    import os

    import warp.examples

    from voxcol.mesh_input import read_surface

    s = read_surface(os.path.join(warp.examples.get_asset_directory(), "bunny.usd"), scale=0.125)
    from voxcol.mesh_lattice import SurfaceQuery

    reports = {}
    below_ears = s.vertices[:, 2] < s.vertices[:, 2].min() + 0.75 * s.extent[2]
    for h in (0.0025, 0.002):
        body = body_from_surface(s, h, SOFT, name="bunny", embed=False)
        r = reports[h] = body.mesh_report
        # The input's vertices below the ears against the body's outer surface (measured
        # 95th percentile 0.086 h and 0.084 h, worst 0.217 h and 0.153 h; 0.241 h and 0.186 h
        # before _fit_rims_paired; 0.333 h and 0.338 h
        # with every vertex snapped onto a crease held in the sliding pass, those whose chords
        # are beyond 0.15 h too; before the rim
        # fit's slides 0.092 h and 0.088 h, worst 0.429 h and 0.349 h; before crease
        # fitting and the diagonal choice 0.133 h and 0.126 h, worst 0.48 h and 0.42 h)
        x = body.rest_positions.numpy().astype(np.float64)
        d = SurfaceQuery(x, body.outer_surface_triangles_np, winding=False).distance(s.vertices[below_ears]) / h
        assert np.percentile(d, 95) <= 0.15 and d.max() <= 0.3  # 0.3 h fails both with the snapped vertices held
        assert r.inverted_cells == 0
        assert abs(r.volume_error) < 0.02  # measured -0.15 % at 2.5 mm, -0.08 % at 2 mm
        # The body's surface stays near the bunny's everywhere (measured 1.05 h and 0.92 h
        # at its worst sample, in the ears; 0.97 h and 1.32 h with the manifold repair's
        # table alone, which took out deep cells meeting the core by an edge; 1.65 h and 1.63 h with the failed thin cells
        # dropped, the split's odd corners left and the smoothing taking a miss for a surface
        # point (holes in the core's middle, a riser's corner on the far flank: a face from
        # flank to flank); before, a rim face whose corners' surface points fall
        # on both flanks; 1.65 h and 1.73 h with the relaxation guard's outer vertices left
        # on chords up to 0.75 h inside the ears, 1.75 h at 2.5 mm with outer vertices left
        # 3 h along a missed ray); the other way round the ears' tips are reached to 0.96 h
        # and 0.84 h (1.30 h and 0.97 h with the table alone; 1.02 h and 1.36 h before those three changes; 1.39 h at 2 mm with the chords; 1.15 h and 1.40 h with one outer vertex
        # per core vertex; 4.77 h and 6.78 h before the thin parts' core and the guard that
        # leaves folded cells as they are; see README): 0.15 h is not met there
        assert r.hausdorff_body_to_mesh <= 1.2 * h  # fails 1.32 h at 2 mm with the table alone
        assert r.hausdorff_mesh_to_body <= 1.1 * h  # fails 1.30 h at 2.5 mm with the table alone
        # Folded cells left out (holes in the pillow: the core face is the surface there):
        # measured 94 of 116 671 and 90 of 225 361 cells with per-side corners where the core is
        # one cell thin (90 and 88 with the guard's chords, 117 and 108 without the per-side
        # corners, 352 of 115 800 with the old guard; 95 of 116 670 and 90 of 225 361 with the
        # failed thin cells dropped; 57 of 116 851 and 31 of 225 517 with the repair's table
        # alone, 47 of 116 872 and 21 of 225 523 now); the builder
        # itself refuses 5 % of the outer faces
        assert r.pillow_cells_removed <= 0.0006 * r.cells  # 70 and 135: fails the 95 at 2.5 mm before
        assert r.outer_vertices_split > 0
    assert abs(reports[0.002].volume_error) < abs(reports[0.0025].volume_error)  # converging


def _lens(radius=0.03, rim_angle=60.0, rings=24, sections=128):
    """Two spherical caps of ``radius`` [m] meeting at a circular rim where their normals
    differ by ``rim_angle`` [deg] (the intersection of two spheres): (vertices, triangles,
    the rim's radius [m], in the plane z = 0)."""
    theta_rim = math.radians(90.0 - 0.5 * rim_angle)  # the rim's polar angle on each sphere
    c = radius * math.cos(theta_rim)  # each sphere's centre lies c beyond the rim plane
    th, phi = np.meshgrid(np.linspace(0.0, theta_rim, rings + 1)[1:],
                          np.linspace(0.0, 2 * np.pi, sections, endpoint=False), indexing="ij")
    upper = np.stack([radius * np.sin(th) * np.cos(phi), radius * np.sin(th) * np.sin(phi),
                      radius * np.cos(th) - c], axis=-1).reshape(-1, 3)
    lower = upper[:-sections] * [1.0, 1.0, -1.0]  # the rim ring is shared
    vertices = np.concatenate([[[0.0, 0.0, radius - c]], upper, [[0.0, 0.0, c - radius]], lower])
    n_up = 1 + len(upper)

    def ring(k, cap):
        first = 1 if cap == 0 or k == rings - 1 else n_up + 1
        return first + k * sections + np.arange(sections)

    tris = []
    for cap, apex in ((0, 0), (1, n_up)):
        cap_tris = [[apex, a, b] for a, b in zip(ring(0, cap), np.roll(ring(0, cap), -1))]
        for k in range(rings - 1):
            a, b = ring(k, cap), ring(k + 1, cap)
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            cap_tris += np.stack([a, b, b1], 1).tolist() + np.stack([a, b1, a1], 1).tolist()
        cap_tris = np.array(cap_tris)
        tris.append(cap_tris if cap == 0 else cap_tris[:, ::-1])  # the lower cap faces down
    return vertices, np.concatenate(tris), radius * math.sin(theta_rim)


@pytest.mark.parametrize("spacing", [0.004, 0.003])
def test_a_sharp_rim_is_followed_by_crease_fitting(spacing):
    # A lens whose rim is a 60 deg crease, a circle known exactly. The outer vertices are
    # closest points of core corners, which never lie on a convex crease: without crease
    # fitting the outer faces cut across the rim (measured Hausdorff 0.397 h at 4 mm,
    # 0.329 h at 3 mm; the rim circle 0.403 h and 0.346 h off the body); with it the rim's
    # nearest outer vertices are snapped onto it (measured 0.090 h and 0.074 h; the rim
    # circle 0.071 h and 0.037 h off).
    from voxcol.mesh_lattice import SurfaceQuery

    v, t, rim_radius = _lens()
    s = surface_from_arrays(v, t, name="lens")
    chains, corners = feature_lines(s.vertices, s.triangles)
    assert len(chains) == 1 and len(chains[0]) == 129 and len(corners) == 0  # the rim, one closed loop
    on_rim = s.vertices[chains[0]]
    assert np.allclose(np.hypot(on_rim[:, 0], on_rim[:, 1]), rim_radius) and np.allclose(on_rim[:, 2], 0.0)
    phi = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    rim = rim_radius * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)

    def build(creases):
        body = body_from_surface(s, spacing, SOFT, name="lens", embed=False, creases=creases)
        x = body.rest_positions.numpy().astype(np.float64)
        rim_off = SurfaceQuery(x, body.outer_surface_triangles_np, winding=False).distance(rim).max() / spacing
        return body.mesh_report, rim_off

    r, rim_off = build(True)
    assert r.hausdorff <= 0.15 * spacing and rim_off <= 0.15  # the criterion; measured at most 0.090 h
    assert r.inverted_cells == 0
    assert abs(r.volume_error) < 0.025  # measured -1.96 % at 4 mm, -0.90 % at 3 mm (the caps' chords)
    # Positive control: the same build without crease fitting
    r0, rim_off0 = build(False)
    assert r0.hausdorff > 0.25 * spacing and rim_off0 > 0.25  # measured >= 0.329 h
    assert r0.inverted_cells == 0


def test_crease_fitting_leaves_a_smooth_surface_as_it_was():
    # An icosphere's edges bend by 2.9 deg at most: no crease, and no outer face's chord
    # is 0.1 h off (0.085 h at 6 mm), so the build is bit-identical with the pass off.
    s = _sphere()
    assert feature_lines(s.vertices, s.triangles)[0] == []
    a, b = (body_from_surface(s, 0.006, SOFT, name="ball", embed=False, creases=c) for c in (True, False))
    assert np.array_equal(a.rest_positions.numpy(), b.rest_positions.numpy())
    assert np.array_equal(a.surface_triangles_np, b.surface_triangles_np)
    assert np.array_equal(a.cells_np, b.cells_np)


def test_the_diagonal_choice_follows_the_fillet(monkeypatch):
    # The breast mound's 10 mm fillets turn within two or three cells at 4 mm: split along
    # 0-2 everywhere its outer faces measured 0.195 h off (body -> mesh); each face split
    # along its diagonal nearer the surface, 0.107 h (no crease there: its edges bend by
    # 14.1 deg at most, so this is the diagonal choice alone; the rim fit's slides, which
    # move outer vertices, are off here: with them 0.113 h, body -> mesh 0.100 h)
    import os

    import voxcol.mesh_lattice as ml
    from voxcol.mesh_input import read_surface

    monkeypatch.setattr(ml, "RIM_SLIDES", ())

    s = read_surface(os.path.join(os.path.dirname(__file__), "..", "scenes", "meshes", "breast_mound.stl"), units="mm")
    assert feature_lines(s.vertices, s.triangles)[0] == []
    r = body_from_surface(s, 0.004, SOFT, name="mound", embed=False).mesh_report
    r0 = body_from_surface(s, 0.004, SOFT, name="mound", embed=False, creases=False).mesh_report
    assert r.hausdorff <= 0.15 * 0.004 and r.inverted_cells == 0  # measured 0.113 h
    assert r0.hausdorff_body_to_mesh > 0.15 * 0.004  # positive control, measured 0.195 h
    assert r.volume_lattice == r0.volume_lattice  # the cells are the same: only the surface's split differs


@pytest.mark.parametrize("h", [0.004, 0.003])
def test_a_box_s_edges_are_drawn_in_by_crease_fitting(h, monkeypatch):
    # A box's edges and corners are 90 deg creases: the outer vertices are closest points
    # of core corners, which all land on its faces, so without crease fitting the body
    # cuts every edge and corner off (measured Hausdorff 1.210 h at 4 mm, 1.177 h at 3 mm,
    # volume -10.13 % and -6.08 %). Crease fitting alone: 0.757 h and 0.244 h (at 4 mm one
    # corner whose four nearest vertices the guard refused); with the rim fit's slides
    # after it, the crease fit again and the slides again, 0.000 h and 0.132 h, volume
    # +0.03 % both (0.104 h and -0.05 % at 3 mm since the snapped vertices still beyond 0.15 h slide).
    import voxcol.mesh_lattice as ml

    extent = np.array([0.04, 0.03, 0.025])
    m = trimesh.creation.box(extents=extent)
    s = surface_from_arrays(m.vertices, m.faces, name="box")
    chains, corners = feature_lines(s.vertices, s.triangles)
    assert len(chains) == 12 and len(corners) == 8  # the box's edges, broken at its corners
    reports = {c: body_from_surface(s, h, SOFT, name="box", embed=False, creases=c) for c in (True, False)}
    for body in reports.values():
        assert body.mesh_report.inverted_cells == 0
    r, r0 = reports[True].mesh_report, reports[False].mesh_report
    # The body's outer vertices, analytically: on the box's surface, within float32 rounding
    # of the wp.Mesh query and the stored positions (0.1 um)
    x = reports[True].rest_positions.numpy().astype(np.float64)
    gap = np.abs(x[np.unique(reports[True].outer_surface_triangles_np)]) - 0.5 * extent
    assert gap.max() < 1e-7 and np.abs(gap).min(axis=1).max() < 1e-7  # none outside, each on a face
    assert r.hausdorff <= 0.15 * h and abs(r.volume_error) < 0.01  # measured 0.000 h / 0.104 h, +0.03 % / -0.05 %
    assert r0.hausdorff > 1.0 * h and abs(r0.volume_error) > 0.05  # the positive control: >= 1.177 h, <= -6.08 %
    monkeypatch.setattr(ml, "RIM_SLIDES", ())  # the crease fit once, no slides: measured 0.757 h / 0.244 h
    r1 = body_from_surface(s, h, SOFT, name="box", embed=False).mesh_report
    assert r1.hausdorff > 0.2 * h and r1.inverted_cells == 0


def test_a_missed_ray_reads_max_distance_exactly():
    # The kernel returns its float32 copy of max_distance for a miss: 3 h at 2.5 mm is
    # 0.00749999983 there, and ``t < 3 h`` took the miss for a hit 3 h along the ray
    # (the bunny's outer vertices put 1.7 h inside its ears at 2.5 mm, none at 2 mm)
    from voxcol.mesh_lattice import SurfaceQuery

    assert float(np.float32(0.0075)) < 0.0075  # the premise: why the host must map it back
    s = _sphere()
    q = SurfaceQuery(s.vertices, s.triangles, winding=False)
    origins = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.04]])  # a hit at R, and a ray pointing away
    t = q.rays(origins, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), 0.0075)
    assert t[1] == 0.0075 and not t[1] < 0.0075
    assert t[0] == 0.0075  # the sphere (R = 30 mm) lies beyond 7.5 mm: a miss too
    assert abs(q.rays(origins[:1], np.array([[1.0, 0.0, 0.0]]), 0.05)[0] - R) < 2e-4  # a hit, at the facets


def test_a_one_cell_thin_core_gets_a_pillow_corner_per_side(monkeypatch):
    # A disc 2.3 h thick (2 mm spacing), tilted off the grid: the thin parts' core is one
    # cell thin, and where a core vertex's pillow cells lie on both sides of the sheet its
    # one outer vertex serves only one; the others fold and are left out.
    import voxcol.mesh_lattice as ml

    h = 0.002
    m = trimesh.creation.cylinder(radius=0.015, height=2.3 * h, sections=64)
    m.apply_transform(trimesh.transformations.euler_matrix(*np.radians((15, 50, 20))))
    s = surface_from_arrays(m.vertices, m.faces, name="disc")
    r = body_from_surface(s, h, SOFT, name="disc", embed=False).mesh_report
    assert r.inverted_cells == 0
    assert r.outer_vertices_split >= 2  # measured 8 (4 before the odd corners, _odd_corners; 7 before _fit_rims_paired)
    assert r.pillow_cells_removed <= 8  # measured 7
    assert r.hausdorff <= 0.7 * h  # measured 0.533 h (mesh -> body, the disc's rim; 0.620 h before _fit_rims_paired), the same without the split
    # Positive control: one outer vertex per core vertex (measured 10 left out)
    monkeypatch.setattr(ml, "SPLIT_TWO_SIDED", False)
    r0 = body_from_surface(s, h, SOFT, name="disc", embed=False).mesh_report
    assert r0.outer_vertices_split == 0 and r0.pillow_cells_removed >= r.pillow_cells_removed + 2


def test_the_relaxation_guard_s_chord_points_go_back_onto_the_surface():
    # _relax_pillow's guard backs a move off part way: the outer vertex then lies on the
    # chord between two surface points (the bunny's ears: 25 of them 0.15-0.75 h off at
    # 2.5 mm, all its outer vertices beyond 0.15 h). One pillow cell under the top of the
    # sphere (R = 30 mm, h = 2 mm): corner 4's chord point 10 deg either side of its
    # surface point sags R (1 - cos 10 deg) = 0.23 h inside; corner 5's, 2 deg, 0.009 h.
    from voxcol.mesh_lattice import ON_SURFACE_TOL, SurfaceQuery, _guard_on_surface

    h = 0.002
    s = _sphere()
    q = SurfaceQuery(s.vertices, s.triangles, winding=False)
    xy = h * np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]) - 0.5 * h
    x = np.c_[xy, np.full(4, R - 1.5 * h)]  # the inner (core) corners, bit order
    on_sphere, _, _, _ = q.query(np.c_[xy, np.full(4, R)], signed=False)
    t = on_sphere.copy()
    t[0] *= math.cos(math.radians(10.0))  # (radially in: the chord's midpoint)
    t[1] *= math.cos(math.radians(2.0))
    cells = np.arange(8)[None, :]
    beta = np.array([0.5, 0.5, 1.0, 1.0])
    q_chord = cell_quality(np.concatenate([x, t]), cells, h)[0]
    assert q.distance(t[:1])[0] > 0.2 * h and q.distance(t[1:2])[0] < ON_SURFACE_TOL * h  # the premise
    out = _guard_on_surface(q, x, t, beta, cells, np.array([0.05]), h)
    assert q.distance(out[:1])[0] < 0.01 * h  # on the facets (the closest point: 0 up to float32)
    assert np.array_equal(out[1:], t[1:])  # within ON_SURFACE_TOL, and not moved by the guard: as they were
    q_on = cell_quality(np.concatenate([x, out]), cells, h)[0]
    assert q_on > q_chord  # measured 1.22 -> 1.45: the cell taller at that corner
    # Positive control: a floor the moved cell does not reach keeps the chord point
    kept = _guard_on_surface(q, x, t, beta, cells, np.array([q_on + 1e-3]), h)
    assert np.array_equal(kept, t)
    # and a vertex the guard did not back off (beta 1: its own surface point) is not its business
    assert np.array_equal(_guard_on_surface(q, x, t, np.ones(4), cells, np.array([0.05]), h), t)


def test_the_tangential_smoothing_leaves_a_vertex_whose_neighbours_mean_is_off_the_surface():
    # _relax_pillow's smoothing moves an outer vertex to the surface point closest to its
    # neighbours' mean. A query that finds no surface within its reach returns the point
    # itself (face -1), which read as a point on the surface: the vertex went to the mean,
    # off the surface by more than h. On the sphere (R = 30 mm, h = 2 mm): the north pole
    # with its neighbours on the equator at +x and -x (their mean the centre, R = 15 h off)
    # stays; the equator point 10 deg from +y, with neighbours 5 deg either side of +y (their
    # mean 0.0038 R = 0.06 h inside), goes onto the surface between them.
    from voxcol.mesh_lattice import SurfaceQuery, _smooth_on_surface

    h = 0.002
    s = _sphere()
    q = SurfaceQuery(s.vertices, s.triangles, winding=False)
    a = math.radians(5.0)
    t = R * np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0],
                      [math.sin(2 * a), math.cos(2 * a), 0.0], [math.sin(a), math.cos(a), 0.0],
                      [-math.sin(a), math.cos(a), 0.0]])
    t, _, _, _ = q.query(t, signed=False)  # onto the facets
    edges = np.array([[0, 1], [0, 2], [3, 4], [3, 5]])
    degree = np.bincount(edges.ravel(), minlength=len(t)).astype(np.float64)
    active = np.array([True, False, False, True, False, False])
    out = _smooth_on_surface(q, t, edges, degree, active, h, rounds=1)
    assert np.array_equal(out[0], t[0])  # its mean is 15 h off: no surface point within reach, it stays
    assert np.array_equal(out[[1, 2, 4, 5]], t[[1, 2, 4, 5]])  # not active
    # Positive control: the vertex with a near mean moves, onto the surface by it
    mean = 0.5 * (t[4] + t[5])
    assert np.linalg.norm(out[3] - t[3]) > 2.0 * h  # 10 deg of R: 2.6 h
    assert q.distance(out[3:4])[0] < 1e-3 * h and np.linalg.norm(out[3] - mean) < 0.1 * h  # the mean's 0.06 h


def test_a_cylinder_s_right_angled_rims_are_followed(monkeypatch):
    # A cylinder (R = 20 mm, 30 mm tall, 128 sections) at 4 mm: its two rims are 90 deg
    # creases, circles known exactly. Crease fitting snaps the rim's nearest outer vertices
    # onto it, but the outer vertices are closest points of core corners, spaced along the
    # flanks as the staircase left them, so between the snapped ones the outer faces still
    # cut across the rim (measured 0.550 h, the rim circles 0.568 h off). The rim fit's
    # slides (each vertex of a chord more than 0.1 h off moved along the surface towards
    # a neighbour, where that shortens its chords under the cell and triangle guard), then
    # the crease fit and the slides once more, bring more of them onto and near the rim:
    # measured 0.088 h, the rim circles 0.094 h off.
    import voxcol.mesh_lattice as ml
    from voxcol.mesh_lattice import SurfaceQuery

    h = 0.004
    m = trimesh.creation.cylinder(radius=0.02, height=0.03, sections=128)
    s = surface_from_arrays(m.vertices, m.faces, name="cylinder")
    phi = np.linspace(0.0, 2 * np.pi, 2000, endpoint=False)
    rims = np.concatenate([np.stack([0.02 * np.cos(phi), 0.02 * np.sin(phi), np.full_like(phi, z)], axis=1)
                           for z in (-0.015, 0.015)])

    def build():
        body = body_from_surface(s, h, SOFT, name="cylinder", embed=False)
        x = body.rest_positions.numpy().astype(np.float64)
        return body.mesh_report, SurfaceQuery(x, body.outer_surface_triangles_np, winding=False).distance(rims).max() / h

    r, rim_off = build()
    assert r.hausdorff <= 0.15 * h and rim_off <= 0.15  # the criterion; measured 0.088 h and 0.094 h
    assert r.inverted_cells == 0 and r.pillow_cells_removed == 0
    assert abs(r.volume_error) < 0.01  # measured -0.67 % (-1.60 % without the slides)
    # Positive control: without the slides (crease fitting still on)
    monkeypatch.setattr(ml, "RIM_SLIDES", ())
    r0, rim_off0 = build()
    assert r0.hausdorff > 0.4 * h and rim_off0 > 0.4  # measured 0.550 h and 0.568 h
    assert r0.inverted_cells == 0


def test_rim_corners_move_with_their_inner_vertices(monkeypatch):
    # The cylinder of the test above at 3 mm: after the slides two outer faces still cut
    # across a rim more than 0.3 h deep (measured Hausdorff 0.455 h), and moving the
    # corner alone onto the rim folds its pillow cell. _fit_rims_paired moves the corner's
    # inner vertex with it: no outer triangle beyond 0.15 h (by 15 samples each against
    # the input) and measured 0.169 h (the rest is mesh -> body, the body's faces between
    # the input's 128 sections), with every cell above the guard's floor.
    import voxcol.mesh_lattice as ml
    from voxcol.mesh_lattice import SurfaceQuery

    h = 0.003
    m = trimesh.creation.cylinder(radius=0.02, height=0.03, sections=128)
    s = surface_from_arrays(m.vertices, m.faces, name="cylinder")
    q_in = SurfaceQuery(s.vertices, s.triangles, winding=False)
    bary = np.array([(i / 4, j / 4, (4 - i - j) / 4) for i in range(5) for j in range(5 - i)])

    def build():
        body = body_from_surface(s, h, SOFT, name="cylinder", embed=False)
        x = body.rest_positions.numpy().astype(np.float64)
        p = np.einsum("kb,tbd->tkd", bary, x[body.outer_surface_triangles_np]).reshape(-1, 3)
        off = q_in.distance(p).reshape(len(body.outer_surface_triangles_np), -1).max(axis=1) / h
        return body, off

    body, off = build()
    r = body.mesh_report
    assert (off > 0.15).sum() == 0 and r.hausdorff <= 0.2 * h  # measured 0 and 0.169 h
    x = body.rest_positions.numpy().astype(np.float64)
    assert cell_quality(x, body.cells_np, h).min() >= ml.RELAX_FLOOR  # measured 0.053
    assert r.inverted_cells == 0 and r.pillow_cells_removed == 0
    monkeypatch.setattr(ml, "PAIRED_SWEEPS", 0)  # positive control: measured 2 beyond 0.3 h, 0.455 h
    body0, off0 = build()
    assert (off0 > 0.3).sum() >= 2 and body0.mesh_report.hausdorff > 0.4 * h


def test_the_planning_implant_s_rim_is_followed(monkeypatch):
    # planning_teardrop's implant (the teardrop at 0.8 scale, a 1-cell shell at 4 mm): near
    # its upper pole the rim's meridian radius is about 1.4 h, and the pillow cell at the tip
    # of the core's thin edge wraps it, one outer edge spanning some 75 deg of its arc
    # (0.407 h off, the worst input points at the rim's apex). Sliding the outer vertices
    # along the surface towards their neighbours spreads them along the arc: measured 0.111 h
    # (0.108 h since the grid's count ignores a shift's rounding, which moved this grid half a cell).
    import os

    import voxcol.mesh_lattice as ml
    from voxcol.mesh_input import read_surface

    s = read_surface(os.path.join(os.path.dirname(__file__), "..", "scenes", "meshes", "teardrop_implant.ply"),
                     units="mm", scale=0.8)
    h = 0.004

    def build():
        return body_from_surface(s, h, SOFT, shell_layers=1, name="implant", embed=False).mesh_report

    r = build()
    assert r.hausdorff <= 0.15 * h  # the criterion; measured 0.108 h
    assert r.inverted_cells == 0 and r.pillow_cells_removed == 0
    assert r.min_cell_volume > 0.15 * r.median_cell_volume  # measured 0.272 (0.271 without the slides)
    assert abs(r.volume_error) < 0.02  # measured -1.13 % (-1.15 % without)
    monkeypatch.setattr(ml, "RIM_SLIDES", ())  # positive control
    r0 = build()
    assert r0.hausdorff > 0.3 * h and r0.inverted_cells == 0  # measured 0.341 h (0.407 h on the grid before)


def test_a_corner_on_the_far_side_from_its_cell_s_three_others_is_odd():
    # _split_two_sided's odd corners: a pillow cell whose outer corners' surface normals
    # agree but for one pointing against each of the others (a staircase riser over a
    # one-cell-thin core, that corner on the sheet's far flank). Each pair of normals at
    # 30 deg off the sheet's normal, so that the rule is not a mere sign test on one axis.
    from voxcol.mesh_lattice import _odd_corners

    up = np.array([0.0, 0.5, math.sqrt(0.75)])
    tilt = np.array([0.5, 0.0, math.sqrt(0.75)])
    tn = np.array([up, tilt, up, -up, -tilt, tilt])  # per outer vertex
    rows = np.array([
        [0, 1, 2, 3],  # three agree, the fourth against all three: odd at 3
        [0, 3, 1, 4],  # two and two (a rim face's corners on both flanks): none odd
        [0, 1, 2, 5],  # all four agree: none
        [3, 4, 0, 1],  # two and two again, the other way round
        [4, 3, 0, 4],  # three agree (on the far side), the third corner against them: odd at 2
    ])
    odd = _odd_corners(tn, rows)
    assert odd.tolist() == [[False, False, False, True], [False] * 4, [False] * 4, [False] * 4,
                            [False, False, True, False]]


def _edge_pair(extra=()):
    """Labels (k, j, i) of a 4 x 4 x 4 grid with cells A (i, j, k) = (1, 1, 1) and B = (2, 2, 1),
    which meet by an edge only, and the cells ``extra`` kept too."""
    from voxcol.mesh_lattice import KEPT, OUTSIDE

    labels = np.full((4, 4, 4), OUTSIDE, dtype=np.int64)
    for i, j, k in ((1, 1, 1), (2, 2, 1)) + tuple(extra):
        labels[k, j, i] = KEPT
    return labels


@pytest.mark.parametrize("bridge", [(2, 1, 1), (1, 2, 1)])
def test_the_manifold_repair_bridges_an_edge_through_whichever_cell_may_go_in(bridge):
    # Two kept cells meeting by an edge share pillow corners that must be two: the repair
    # puts in a cell beside both (either of two does it) where that cell may go in (wholly
    # inside the surface). Its table names one of the two; with only the other allowed it
    # took a cell out instead (on the bunny: cells whose corners all lay 0.2 h deep).
    from voxcol.mesh_lattice import KEPT, _make_manifold

    labels = _edge_pair()
    may_add = np.zeros(labels.shape, dtype=bool)
    i, j, k = bridge
    may_add[k, j, i] = True
    depth = np.full(labels.shape, 0.1)  # given the depths, the repair looks beyond the table's fix
    assert _make_manifold(labels, may_add, depth) == 0  # none taken out
    assert labels[1, 1, 1] == KEPT and labels[1, 2, 2] == KEPT and labels[k, j, i] == KEPT
    assert (labels == KEPT).sum() == 3  # the bridge only
    # Positive control: with no cell allowed in, one of the two goes
    labels = _edge_pair()
    assert _make_manifold(labels, np.zeros(labels.shape, dtype=bool), depth) == 1 and (labels == KEPT).sum() == 1


def test_the_manifold_repair_s_table_alone_bridges_through_one_cell_only():
    # The positive control of the test above: by the table alone (no depths, as next to a
    # pocket) one of the two bridges is its fix and the other is not, so that with only the
    # other allowed in a cell is taken out instead
    from voxcol.mesh_lattice import KEPT, _make_manifold

    taken = []
    for i, j, k in ((2, 1, 1), (1, 2, 1)):
        labels = _edge_pair()
        may_add = np.zeros(labels.shape, dtype=bool)
        may_add[k, j, i] = True
        taken.append(_make_manifold(labels, may_add))
    assert sorted(taken) == [0, 1]


def test_the_manifold_repair_keeps_the_deepest_group():
    # A (1, 1, 1) meets B (2, 2, 1) by an edge, B with D (2, 2, 0) under it: with no cell
    # allowed in, the repair takes one group out. By size it keeps {B, D}; given the cells'
    # depths it keeps the one holding the deepest cell: A, 0.5 h deep, against 0.1 h (a hole
    # in the core's middle costs the surface more than a shaved cell at its edge).
    from voxcol.mesh_lattice import KEPT, _make_manifold

    depth = np.full((4, 4, 4), 0.1)
    depth[1, 1, 1] = 0.5
    none = np.zeros((4, 4, 4), dtype=bool)
    labels = _edge_pair(extra=[(2, 2, 0)])
    _make_manifold(labels, none, depth)
    assert labels[1, 1, 1] == KEPT and labels[1, 2, 2] != KEPT and labels[0, 2, 2] != KEPT
    # Positive control: by size (no depths) A goes (and B with it: at the edge's upper end
    # A and B alone are two groups of one, and the table keeps the first)
    labels = _edge_pair(extra=[(2, 2, 0)])
    _make_manifold(labels, none)
    assert labels[1, 1, 1] != KEPT and labels[0, 2, 2] == KEPT
