"""Lattice builders: counts, spring sanity, closed outward surfaces, volume convergence,
layers, vertex sets, the shell's cavity and rejection of bad input."""

import math
import subprocess
import sys

import numpy as np
import pytest

from voxcol import Material
from voxcol import lattice
from voxcol.body import hex_volumes

MAT = Material("test", youngs_modulus=3.0e3, density=1000.0)
SKIN = Material("skin", youngs_modulus=50.0e3, density=1100.0)
FAT = Material("fat", youngs_modulus=3.0e3, density=900.0)
AXES = (0.05, 0.04, 0.03)
WALL = 0.008


def enclosed_volume(x, tris):
    """Divergence theorem, written out here so the test does not lean on voxcol."""
    p = np.asarray(x, dtype=np.float64)[np.asarray(tris)]
    return float(np.sum(p[:, 0] * np.cross(p[:, 1], p[:, 2])) / 6.0)


def rest(body):
    return body.rest_positions.numpy().astype(np.float64)


BUILDERS = {
    "slab": lambda d: lattice.slab((0.03, 0.02, 0.04), 0.01, MAT, device=d),
    "slab_layered": lambda d: lattice.slab((0.03, 0.02, 0.03), 0.01, [(0.002, SKIN), (0.028, FAT)], device=d),
    "cylinder": lambda d: lattice.cylinder(0.03, 0.02, 0.01, MAT, device=d),
    "cylinder_elliptical": lambda d: lattice.cylinder(0.03, 0.02, 0.01, MAT, mapping="elliptical", device=d),
    "cylinder_rounded": lambda d: lattice.cylinder(0.03, 0.02, 0.005, MAT, edge_radius=0.01, device=d),
    "ellipsoid": lambda d: lattice.ellipsoid(AXES, 0.01, MAT, device=d),
    "ellipsoid_elliptical": lambda d: lattice.ellipsoid(AXES, 0.01, MAT, mapping="elliptical", device=d),
    "shell1": lambda d: lattice.ellipsoid(AXES, 0.01, MAT, shell_layers=1, device=d),
    "shell2": lambda d: lattice.ellipsoid(AXES, 0.01, MAT, shell_layers=2, shell_thickness=WALL, device=d),
    "ellipsoid_18": lambda d: lattice.ellipsoid(AXES, 0.01, MAT, neighbourhood=18, device=d),
}


@pytest.fixture(params=sorted(BUILDERS))
def built(request, device):
    return request.param, BUILDERS[request.param](device)


# -- counts ------------------------------------------------------------------------
@pytest.mark.parametrize("neighbourhood", [26, 18])
def test_slab_counts_match_the_closed_form(device, neighbourhood):
    nx, ny, nz = 3, 2, 4
    body = lattice.slab((0.03, 0.02, 0.04), 0.01, MAT, device=device, neighbourhood=neighbourhood)
    assert body.num_vertices == (nx + 1) * (ny + 1) * (nz + 1)
    assert len(body.cells_np) == nx * ny * nz
    edges = nx * (ny + 1) * (nz + 1) + (nx + 1) * ny * (nz + 1) + (nx + 1) * (ny + 1) * nz
    faces = nx * ny * (nz + 1) + nx * (ny + 1) * nz + (nx + 1) * ny * nz
    body_diagonals = 4 * nx * ny * nz if neighbourhood == 26 else 0
    assert body.num_springs == edges + 2 * faces + body_diagonals
    surface_quads = 2 * (nx * ny + ny * nz + nx * nz)
    assert len(body.surface_triangles_np) == 2 * surface_quads


def test_cylinder_and_shell_counts(device):
    n, nz = 3, 2  # radius 0.03 and height 0.02 at spacing 0.01
    cyl = lattice.cylinder(0.03, 0.02, 0.01, MAT, device=device)
    assert cyl.num_vertices == (2 * n + 1) ** 2 * (nz + 1)
    assert len(cyl.cells_np) == (2 * n) ** 2 * nz
    assert len(cyl.vertex_sets["side"]) == 8 * n * (nz + 1)
    shell = lattice.ellipsoid(AXES, 0.01, MAT, shell_layers=2, shell_thickness=WALL, device=device)
    na, nb, nc = 5, 4, 3
    boundary = (2 * na + 1) * (2 * nb + 1) * (2 * nc + 1) - (2 * na - 1) * (2 * nb - 1) * (2 * nc - 1)
    quads = 2 * (4 * na * nb + 4 * nb * nc + 4 * na * nc)
    assert shell.num_vertices == 3 * boundary
    assert len(shell.cells_np) == 2 * quads
    assert len(shell.vertex_sets["outer"]) == len(shell.vertex_sets["inner"]) == boundary


# -- springs and cells -------------------------------------------------------------
def test_springs_unique_and_of_positive_length(built):
    _, body = built
    pairs = np.sort(body.spring_pairs_np, axis=1)
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    x = rest(body)
    length = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    assert length.min() > 0.05 * body.spacing
    np.testing.assert_allclose(body.springs.rest_length.numpy(), length, rtol=1e-5)


def test_cells_positive_and_match_the_mass(built):
    _, body = built
    vol = hex_volumes(rest(body), body.cells_np)
    assert vol.min() > 0.0
    density = np.array([m.density for m in body.materials])[body.cell_materials_np]
    np.testing.assert_allclose(body.total_mass, np.sum(density * vol), rtol=1e-5)


def test_concentric_maps_keep_cells_full_sized_as_the_lattice_refines(device):
    # The default maps keep the smallest cell a fixed fraction of the typical one;
    # the smooth elliptical maps let the corner cells collapse (documented trade-off).
    def ratio(body):
        vol = hex_volumes(rest(body), body.cells_np)
        return vol.min() / np.median(vol)

    # Measured smallest / median cell volume at h = 10 and 5 mm: cylinder 0.900 and 0.900,
    # ellipsoid 0.546 and 0.449 (concentric); elliptical ellipsoid 0.151 and 0.037.
    for h in (0.01, 0.005):
        assert ratio(lattice.cylinder(0.05, 0.02, h, MAT, device=device)) > 0.89
        assert ratio(lattice.ellipsoid(AXES, h, MAT, device=device)) > 0.44
    coarse = ratio(lattice.ellipsoid(AXES, 0.01, MAT, mapping="elliptical", device=device))
    fine = ratio(lattice.ellipsoid(AXES, 0.005, MAT, mapping="elliptical", device=device))
    assert 0.0 < fine < 0.3 * coarse  # measured 0.25: the corner cells collapse as h shrinks


# -- surface -----------------------------------------------------------------------
def test_surface_closed_consistent_and_outward(built):
    label, body = built
    tris = body.surface_triangles_np.astype(np.int64)
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    _, directed_counts = np.unique(directed, axis=0, return_counts=True)
    assert directed_counts.max() == 1, "a directed edge appears twice: inconsistent orientation"
    _, undirected_counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert np.all(undirected_counts == 2), "surface not closed or not manifold"
    assert enclosed_volume(rest(body), tris) > 0.0
    if label.startswith("shell"):
        outer = np.isin(tris, body.vertex_sets["outer"]).all(axis=1)
        inner = np.isin(tris, body.vertex_sets["inner"]).all(axis=1)
        assert np.all(outer ^ inner), "a shell's surface is its outer and inner layers only"


# -- volume against the analytic shapes ----------------------------------------------
def relative_errors(make, exact, spacings):
    errs = []
    for h in spacings:
        body = make(h)
        v_surface = enclosed_volume(rest(body), body.surface_triangles_np)
        v_mass = body.total_mass / MAT.density
        # Masses come from float64 cell volumes; the surface sees float32 positions.
        assert v_mass == pytest.approx(v_surface, rel=1e-5)
        errs.append((v_mass - exact) / exact)
    return errs


def assert_converges(errs):
    # O(h^2): halving h divides the error by 4. Measured 3.966-3.999 for every shape
    # and map; 3.9-4.1 holds that (an O(h) or O(h^3) term would move it well outside).
    for coarse, fine in zip(errs, errs[1:]):
        assert 3.9 < coarse / fine < 4.1, errs


def test_slab_volume_is_exact(device):
    body = lattice.slab((0.037, 0.021, 0.013), 0.005, MAT, center=(0.1, -0.2, 0.3), device=device)
    exact = 0.037 * 0.021 * 0.013
    assert body.total_mass / MAT.density == pytest.approx(exact, rel=1e-12)
    assert enclosed_volume(rest(body), body.surface_triangles_np) == pytest.approx(exact, rel=1e-5)


@pytest.mark.parametrize("mapping", lattice.MAPPINGS)
def test_cylinder_volume_converges(device, mapping):
    r, length = 0.05, 0.02
    spacings = (0.01, 0.005, 0.0025) if mapping == "concentric" else (0.01, 0.005)
    errs = relative_errors(lambda h: lattice.cylinder(r, length, h, MAT, mapping=mapping, device=device),
                           math.pi * r * r * length, spacings)
    assert all(e < 0.0 for e in errs)  # an inscribed polygon
    assert abs(errs[0]) < 0.005  # measured 0.41 % (concentric), 0.42 % (elliptical) at h = 10 mm
    assert_converges(errs)


def test_rounded_cylinder_volume_converges_to_the_filleted_solid(device):
    """Both rims rounded to e: each loses (1 - pi/4) e^2 of its (rho, z) section, whose
    centroid lies 0.2234 e inside the radius (Pappus: the corner square less the
    quarter disk has its centroid e / (6 (1 - pi/4)) = 0.7766 e from the fillet's
    centre)."""
    r, length, e = 0.03, 0.02, 0.01
    corner = 1.0 - math.pi / 4.0
    exact = math.pi * r * r * length - 2.0 * corner * e * e * 2.0 * math.pi * (r - e + e / (6.0 * corner))
    make = lambda h: lattice.cylinder(r, length, h, MAT, edge_radius=e, device=device)  # noqa: E731
    errs = relative_errors(make, exact, (0.005, 0.0025, 0.00125))
    assert all(e < 0.0 for e in errs)  # inscribed in the circle and in the arcs
    assert abs(errs[0]) < 0.025  # measured -1.81 % at h = 5 mm (two cells across the fillet)
    for coarse, fine in zip(errs, errs[1:]):
        assert 3.7 < coarse / fine < 4.3, errs  # O(h^2), measured 3.92 and 3.98
    body = make(0.005)
    x = rest(body)
    rho = np.hypot(x[:, 0], x[:, 1])
    on_arc = (rho > r - e + 1e-9) & (np.abs(x[:, 2]) > length / 2 - e + 1e-9)
    dist = np.hypot(rho[on_arc] - (r - e), np.abs(x[on_arc, 2]) - (length / 2 - e))
    assert on_arc.sum() > 0 and dist.max() <= e * (1 + 1e-6)  # nothing outside the fillet
    assert rho.max() == pytest.approx(r, rel=1e-6) and np.abs(x[:, 2]).max() == pytest.approx(length / 2, rel=1e-6)
    assert hex_volumes(x, body.cells_np).min() > 0.3 * np.median(hex_volumes(x, body.cells_np))
    with pytest.raises(ValueError, match="edge_radius must not exceed"):
        lattice.cylinder(r, length, 0.005, MAT, edge_radius=0.011, device=device)


@pytest.mark.parametrize("mapping", lattice.MAPPINGS)
def test_ellipsoid_volume_converges(device, mapping):
    a, b, c = AXES
    spacings = (0.01, 0.005, 0.0025) if mapping == "concentric" else (0.01, 0.005)
    errs = relative_errors(lambda h: lattice.ellipsoid(AXES, h, MAT, mapping=mapping, device=device),
                           4.0 / 3.0 * math.pi * a * b * c, spacings)
    assert all(e < 0.0 for e in errs)  # an inscribed polyhedron
    assert abs(errs[0]) < 0.02  # measured 1.90 % with either map at h = 10 mm
    assert_converges(errs)


@pytest.mark.parametrize("layers", [1, 2])
def test_shell_volume_converges(device, layers):
    # The inner surface is the ellipsoid (a-t, b-t, c-t), not an offset surface, so
    # 4/3 pi (abc - (a-t)(b-t)(c-t)) is the exact volume of what is meshed. Both
    # polyhedra are the same unit cube-sphere scaled per axis, so the shell's relative
    # error equals the solid's; the wall is held fixed while the spacing halves.
    a, b, c = AXES
    t = WALL
    exact = 4.0 / 3.0 * math.pi * (a * b * c - (a - t) * (b - t) * (c - t))
    errs = relative_errors(
        lambda h: lattice.ellipsoid(AXES, h, MAT, shell_layers=layers, shell_thickness=t, device=device),
        exact, (0.01, 0.005, 0.0025))
    assert all(e < 0.0 for e in errs)
    assert abs(errs[0]) < 0.02  # measured 1.90 % (the solid's, as said above)
    assert_converges(errs)


# -- the shell's cavity --------------------------------------------------------------
def test_cavity_triangles_give_the_positive_cavity_volume(device):
    a, b, c = AXES
    body = lattice.ellipsoid(AXES, 0.005, MAT, center=(0.01, 0.02, -0.03), shell_layers=2,
                             shell_thickness=WALL, device=device)
    cavity = lattice.cavity_triangles(body)
    assert cavity is body.inner_surface_triangles_np and cavity.dtype == np.int32
    assert np.isin(cavity, body.vertex_sets["inner"]).all()
    x = rest(body)
    v_cavity = enclosed_volume(x, cavity)
    exact = 4.0 / 3.0 * math.pi * (a - WALL) * (b - WALL) * (c - WALL)
    # An inscribed polyhedron, as the solid: measured 0.480 % below at h = 5 mm.
    assert exact * (1 - 0.006) < v_cavity < exact
    assert lattice.cavity_volume(body) == pytest.approx(v_cavity, rel=1e-6)
    # Outer surface minus cavity is the wall.
    v_outer = enclosed_volume(x, body.surface_triangles_np[np.isin(body.surface_triangles_np,
                                                                   body.vertex_sets["outer"]).all(axis=1)])
    assert v_outer - v_cavity == pytest.approx(enclosed_volume(x, body.surface_triangles_np), rel=1e-5)
    # Cavity normals point from the centre outward, into the wall.
    p = x[cavity]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, p.mean(axis=1) - (0.01, 0.02, -0.03)) > 0.0)
    on_device = body.inner_surface_triangles
    assert on_device.shape == cavity.shape
    np.testing.assert_array_equal(on_device.numpy(), cavity)
    assert body.shell_thickness == WALL


def test_solid_has_no_cavity(device):
    with pytest.raises(ValueError, match="body must be a shell"):
        lattice.cavity_triangles(lattice.ellipsoid(AXES, 0.01, MAT, device=device))


# -- layers ------------------------------------------------------------------------
def test_layered_slab_puts_stiff_skin_on_top(device):
    lx, ly, lz, h = 0.04, 0.03, 0.03, 0.01
    cz = 0.05
    body = lattice.slab((lx, ly, lz), h, [(0.002, SKIN), (0.028, FAT)], center=(0, 0, cz), device=device)
    nx, ny = 4, 3
    assert [m.name for m in body.materials] == ["skin", "fat"]
    counts = np.bincount(body.cell_materials_np, minlength=2)
    assert counts.tolist() == [nx * ny * 1, nx * ny * 3]  # skin rounds up to 1 cell, fat 2.8 -> 3
    x = rest(body)
    centroid_z = x[body.cells_np][:, :, 2].mean(axis=1)
    assert centroid_z[body.cell_materials_np == 0].min() > centroid_z[body.cell_materials_np == 1].max()
    levels = np.unique(np.round(x[:, 2], 9))
    np.testing.assert_allclose(levels[-2:], [cz - 0.002, cz], atol=1e-7)  # the interface is exact
    k = body.springs.stiffness.numpy()
    pairs = body.spring_pairs_np
    top = np.isin(pairs, body.vertex_sets["top"]).all(axis=1)
    bottom = np.isin(pairs, body.vertex_sets["bottom"]).all(axis=1)
    # The top and bottom faces hold the same in-plane links, so spring by spring the
    # ratio is the ratio of the moduli.
    np.testing.assert_allclose(np.sort(k[top]) / np.sort(k[bottom]), SKIN.youngs_modulus / FAT.youngs_modulus,
                               rtol=1e-5)
    assert np.all(body.spring_material_np[top] == 0) and np.all(body.spring_material_np[bottom] == 1)
    mass = body.total_mass
    assert mass == pytest.approx(lx * ly * (0.002 * SKIN.density + 0.028 * FAT.density), rel=1e-9)


def test_layer_thicknesses_are_scaled_to_the_slab(device):
    # 0.031 is within half a cell of lz = 0.03: accepted, and the slab keeps lz.
    body = lattice.slab((0.02, 0.02, 0.03), 0.01, [(0.011, SKIN), (0.02, FAT)], device=device)
    z = rest(body)[:, 2]
    assert z.min() == pytest.approx(-0.03, abs=1e-7) and z.max() == pytest.approx(0.0, abs=1e-7)
    assert np.bincount(body.cell_materials_np).tolist() == [4, 8]


# -- vertex sets -------------------------------------------------------------------
def test_slab_vertex_sets(device):
    c = np.array([0.01, -0.02, 0.1])
    lx, ly, lz = 0.04, 0.03, 0.02
    body = lattice.slab((lx, ly, lz), 0.01, MAT, center=c, device=device)
    x = rest(body)
    sets = body.vertex_sets
    np.testing.assert_allclose(x[sets["top"], 2], c[2], atol=1e-7)
    np.testing.assert_allclose(x[sets["bottom"], 2], c[2] - lz, atol=1e-7)
    assert len(sets["top"]) == len(sets["bottom"]) == 5 * 4
    lateral = (np.isclose(np.abs(x[:, 0] - c[0]), lx / 2, atol=1e-7)
               | np.isclose(np.abs(x[:, 1] - c[1]), ly / 2, atol=1e-7))
    np.testing.assert_array_equal(sets["sides"], np.flatnonzero(lateral))
    w = body.inv_masses.numpy()
    assert np.all(w[sets["bottom"]] == 0.0)
    assert np.all(np.delete(w, sets["bottom"]) > 0.0)
    free = lattice.slab((lx, ly, lz), 0.01, MAT, fix_bottom=False, device=device)
    assert np.all(free.inv_masses.numpy() > 0.0)
    lo, hi = body.bounds()
    np.testing.assert_allclose(lo, c - (lx / 2, ly / 2, lz), atol=1e-7)
    np.testing.assert_allclose(hi, c + (lx / 2, ly / 2, 0.0), atol=1e-7)


@pytest.mark.parametrize("mapping", lattice.MAPPINGS)
def test_cylinder_vertex_sets(device, mapping):
    c = np.array([0.1, 0.2, -0.05])
    r, length = 0.03, 0.02
    body = lattice.cylinder(r, length, 0.01, MAT, center=c, mapping=mapping, device=device)
    x = rest(body)
    sets = body.vertex_sets
    np.testing.assert_allclose(x[sets["top"], 2], c[2] + length / 2, atol=1e-7)
    np.testing.assert_allclose(x[sets["bottom"], 2], c[2] - length / 2, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(x[sets["side"], :2] - c[:2], axis=1), r, rtol=1e-6)
    off_side = np.delete(np.arange(body.num_vertices), sets["side"])
    assert np.linalg.norm(x[off_side, :2] - c[:2], axis=1).max() < r * (1 - 1e-3)
    assert np.all(body.inv_masses.numpy() > 0.0)


@pytest.mark.parametrize("shell_layers", [None, 1, 2])
def test_ellipsoid_vertex_sets(device, shell_layers):
    c = np.array([0.0, 0.01, 0.2])
    body = lattice.ellipsoid(AXES, 0.01, MAT, center=c, shell_layers=shell_layers, device=device)
    x = rest(body) - c
    sets = body.vertex_sets

    def level(points, axes):
        return np.sum((points / np.asarray(axes)) ** 2, axis=1)

    np.testing.assert_allclose(level(x[sets["outer"]], AXES), 1.0, rtol=1e-5)
    assert np.all(x[sets["bottom_half"], 2] < 0.0)
    others = np.delete(np.arange(body.num_vertices), sets["bottom_half"])
    assert np.all(x[others, 2] >= -1e-9)
    if shell_layers is None:
        assert "inner" not in sets
        assert set(np.unique(body.surface_triangles_np)) == set(sets["outer"])
    else:
        t = shell_layers * 0.01
        np.testing.assert_allclose(level(x[sets["inner"]], np.asarray(AXES) - t), 1.0, rtol=1e-5)
        assert body.shell_thickness == pytest.approx(t)
        assert set(np.unique(body.surface_triangles_np)) == set(sets["outer"]) | set(sets["inner"])


# -- spacing -----------------------------------------------------------------------
def test_actual_spacing_stays_close_to_the_target():
    for ratio in np.linspace(1.0, 40.0, 997):
        n = lattice.cells_along(ratio, 1.0)
        assert n >= 1 and 1 / 1.5 <= ratio / n / 1.0 <= 1.5
        others = [m for m in (n - 1, n + 1) if m >= 1]
        assert all(abs(math.log(ratio / n)) <= abs(math.log(ratio / m)) + 1e-12 for m in others)
    assert lattice.cells_along(0.1, 0.01) == 10  # 0.1 / 0.01 is 9.999... in binary


def test_body_spacing_is_the_one_used(device):
    body = lattice.slab((0.1, 0.1, 0.05), 0.007, MAT, device=device)
    assert body.spacing == pytest.approx(0.05 / 7)  # 0.1/14 and 0.05/7 are both 0.00714
    assert len(np.unique(np.round(rest(body)[:, 0], 8))) == 15


# -- bad input ---------------------------------------------------------------------
def _slab(**kw):
    args = dict(size=(0.04, 0.03, 0.02), spacing=0.01, layers=MAT)
    args.update(kw)
    return lambda: lattice.slab(**args)


def _cyl(**kw):
    args = dict(radius=0.03, height=0.02, spacing=0.01, material=MAT)
    args.update(kw)
    return lambda: lattice.cylinder(**args)


def _ell(**kw):
    args = dict(semi_axes=AXES, spacing=0.01, material=MAT)
    args.update(kw)
    return lambda: lattice.ellipsoid(**args)


BAD = [
    (_slab(size=(0.04, -0.03, 0.02)), r"size ly.*-0\.03"),
    (_slab(size=(0.04, 0.03, float("nan"))), r"size.*nan"),
    (_slab(size=(0.04, 0.03)), r"size"),
    (_slab(size="big"), r"size.*'big'"),
    (_slab(spacing=0.0), r"spacing.*0\.0"),
    (_slab(spacing=-0.01), r"spacing.*-0\.01"),
    (_slab(spacing=float("inf")), r"spacing.*inf"),
    (_slab(spacing="1cm"), r"spacing.*'1cm'"),
    (_slab(spacing=0.025), r"spacing must not exceed.*size lz.*0\.025"),
    (_slab(layers="skin"), r"layers.*'skin'"),
    (_slab(layers=[]), r"layers"),
    (_slab(layers=[(0.02, MAT, 1)]), r"layers\[0\]"),
    (_slab(layers=[(-0.01, SKIN), (0.03, FAT)]), r"layers\[0\] thickness.*-0\.01"),
    (_slab(layers=[(0.01, SKIN), (0.01, "fat")]), r"layers\[1\] material.*'fat'"),
    (_slab(layers=[(0.002, SKIN), (0.01, FAT)]), r"layers thicknesses must sum.*0\.012"),
    (_slab(center=(0, 0)), r"center"),
    (_slab(center=(0, 0, float("inf"))), r"center"),
    (_slab(fix_bottom="yes"), r"fix_bottom.*'yes'"),
    (_slab(name=3), r"name.*3"),
    (_slab(neighbourhood=6), r"neighbourhood.*6"),
    (_slab(neighbourhood=True), r"neighbourhood.*True"),
    (_slab(device=0), r"device.*0"),
    (_cyl(radius=0.0), r"radius.*0\.0"),
    (_cyl(radius=float("nan")), r"radius.*nan"),
    (_cyl(height=-1.0), r"height.*-1\.0"),
    (_cyl(spacing=0.025), r"spacing must not exceed.*height.*0\.025"),
    (_cyl(material=None), r"material.*None"),
    (_cyl(mapping="square"), r"mapping.*'square'"),
    (_cyl(center="origin"), r"center"),
    (_ell(semi_axes=(0.05, 0.04)), r"semi_axes"),
    (_ell(semi_axes=(0.05, -0.04, 0.03)), r"semi_axes b.*-0\.04"),
    (_ell(spacing=0.04), r"spacing must not exceed.*semi-axis c.*0\.04"),
    (_ell(material=FAT.name), r"material.*'fat'"),
    (_ell(mapping=None), r"mapping.*None"),
    (_ell(shell_layers=0), r"shell_layers.*0"),
    (_ell(shell_layers=1.5), r"shell_layers.*1\.5"),
    (_ell(shell_layers=True), r"shell_layers.*True"),
    (_ell(shell_thickness=0.005), r"shell_thickness needs shell_layers"),
    (_ell(shell_layers=1, shell_thickness=-0.005), r"shell_thickness.*-0\.005"),
    (_ell(shell_layers=1, shell_thickness=0.03), r"shell_thickness must be below.*0\.03"),
    (_ell(shell_layers=2, spacing=0.02), r"shell_thickness \(default.*0\.04"),
]


@pytest.mark.parametrize("make, match", BAD, ids=[m for _, m in BAD])
def test_bad_input_names_the_parameter(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# -- import ------------------------------------------------------------------------
def test_import_starts_no_warp_runtime():
    # Without the runtime no kernel can have been built: the module is numpy at import.
    # (warp 1.19 keeps the runtime in warp._src.context; older releases in warp.context)
    code = ("import importlib, warp as wp; wp.config.quiet = True; import voxcol.lattice\n"
            "try:\n    c = importlib.import_module('warp._src.context')\n"
            "except ImportError:\n    c = importlib.import_module('warp.context')\n"
            "print(c.runtime is None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "True", out.stdout + out.stderr


def test_slab_pocket_is_cut_down_to_the_wall(device):
    center, axes = (0.0, 0.0, 0.012), (0.03, 0.03, 0.012)
    body = lattice.slab((0.1, 0.1, 0.04), 0.005, Material(), center=(0.0, 0.0, 0.04), pocket=(center, axes),
                        device=device)
    full = lattice.slab((0.1, 0.1, 0.04), 0.005, Material(), center=(0.0, 0.0, 0.04), device=device)
    x = body.rest_positions.numpy().astype(np.float64)
    r = (x - np.array(center)) / np.array(axes)  # no vertex left inside the pocket
    assert not np.any((r ** 2).sum(axis=1) < 1.0 - 1e-5)
    assert not np.any((r[:, 2] < -1e-5) & ((r[:, :2] ** 2).sum(axis=1) < 1.0 - 1e-5))
    assert len(body.cells_np) < len(full.cells_np)
    pocket = x[body.vertex_sets["pocket"]]
    assert len(pocket) > 0 and np.all(np.linalg.norm((pocket - center) / axes, axis=1) < 1.6)
    # The cut leaves a closed, outward surface with the pocket's volume missing.
    from voxcol.body import signed_volume
    missing = signed_volume(full.rest_positions.numpy(), full.surface_triangles_np) - \
        signed_volume(x, body.surface_triangles_np)
    # Independently in numpy: the full slab's regular 5 mm cells (20 x 20 x 8, from z = 0
    # up to 0.04) with a corner strictly inside the half ellipsoid above the pocket's
    # centre or the elliptic cylinder under it, down to the wall (the docstring's rule).
    h = 0.005
    ijk = np.stack(np.meshgrid(np.arange(20), np.arange(20), np.arange(8), indexing="ij"), -1).reshape(-1, 3)
    lo = np.array([-0.05, -0.05, 0.0]) + ijk * h
    corners = lo[:, None] + h * np.array([[b & 1, b >> 1 & 1, b >> 2 & 1] for b in range(8)])
    q = (corners - np.array(center)) / np.array(axes)
    in_pocket = ((q ** 2).sum(axis=2) < 1.0) | ((q[..., 2] < 0.0) & ((q[..., :2] ** 2).sum(axis=2) < 1.0))
    removed = int(in_pocket.any(axis=1).sum())
    assert removed == len(full.cells_np) - len(body.cells_np) == 600
    assert missing == pytest.approx(removed * h**3, rel=1e-5)  # float32 positions
    # The cut is no smaller than the pocket itself (half ellipsoid over a cylinder of
    # height c); at h = 5 mm it removes 1.33x its volume (the cells it grazes go too).
    half_ellipsoid_and_cylinder = (2 / 3 * np.pi + np.pi) * axes[0] * axes[1] * axes[2]
    assert half_ellipsoid_and_cylinder < missing < 1.4 * half_ellipsoid_and_cylinder
