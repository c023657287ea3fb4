"""The lattice against a published solution: a flat punch on a bonded layer."""

import os

import pytest

from voxcol.bench import validation

# Hayes, Keer, Herrmann & Mockros (1972), J. Biomech. 5:541, Table 1, flat punch on a
# layer bonded to a rigid base, a/h = 0.2: kappa at nu = 0.30 and 0.35. Typed in here,
# not read from voxcol.validation.
HAYES_A_OVER_H_0_2 = {0.30: 1.207, 0.35: 1.218}


def test_hayes_kappa_interpolates_the_table():
    for nu, kappa in HAYES_A_OVER_H_0_2.items():
        assert validation.hayes_kappa(nu) == pytest.approx(kappa, rel=1e-12)
    # The lattice's nu = 1/4 lies outside the table: the straight line through its two
    # entries, one step of 0.05 back from 0.30.
    k30, k35 = HAYES_A_OVER_H_0_2[0.30], HAYES_A_OVER_H_0_2[0.35]
    assert validation.hayes_kappa(0.25) == pytest.approx(k30 - (k35 - k30), rel=1e-12)
    assert validation.hayes_kappa(0.25) == pytest.approx(1.196, rel=1e-12)  # as the README states


def test_sneddon_force_is_linear_in_depth_and_modulus():
    f = validation.sneddon_hayes_force(0.01, 1e4, 0.001)
    assert f == pytest.approx(2 * 0.01 * 1e4 * 0.001 / (1 - 0.25**2) * 1.196, rel=1e-12)
    assert validation.sneddon_hayes_force(0.01, 2e4, 0.002) == pytest.approx(4 * f, rel=1e-12)


# The runs below repeat bit for bit for a thread count on the CPU; one thread and two
# differ by about 1e-5 in the ratio (measured: 1.082179 against 1.082166 at 1 mm). The
# tolerances, 0.003 on the ratio and 1e-3 relative on the depth, leave over 100x that
# for another device's float32 rounding, and are far inside the README's +-10 %.

def test_flat_punch_reaction_matches_sneddon_with_the_layer_correction(device):
    """The coarsest lattice (a/h = 2), one depth: the quick check."""
    (point,) = validation.indentation(0.005, depths=(0.001,), device=device)
    # The surface under the punch sank 0.9559 mm of the 1 mm driven: the penalty
    # shell's own compression takes the rest.
    assert point.depth == pytest.approx(0.9559e-3, rel=1e-3)
    assert point.ratio == pytest.approx(1.0822, abs=0.003)


# README, "Validation against a published solution": (spacing [m], depth [mm], ratio).
README_TABLE = {
    0.005: [(0.475, 0.990), (0.956, 1.082), (1.920, 1.098)],
    0.0033: [(0.475, 0.948), (0.960, 0.993), (1.932, 1.041)],
    0.0025: [(0.453, 1.030), (0.943, 1.052), (1.926, 1.034)],
}


def check_against_readme(spacing, points, table=README_TABLE, within_10_percent=True):
    assert len(points) == 3
    for point, (depth_mm, ratio) in zip(points, table[spacing]):
        print(f"spacing {spacing * 1e3:.2f} mm: depth {point.depth * 1e3:.4f} mm, ratio {point.ratio:.5f}")
        assert point.depth * 1e3 == pytest.approx(depth_mm, abs=1e-3)  # the table's 3 decimals, rounded
        assert point.ratio == pytest.approx(ratio, abs=0.003)
        if within_10_percent:
            assert abs(point.ratio - 1.0) <= 0.10  # the README's claim: all within +-10 %


@pytest.mark.slow
def test_flat_punch_at_three_depths_reproduces_the_readme_table(device):
    """The coarsest lattice at all three depths (206 s wall in the serial suite at load 4-5)."""
    check_against_readme(0.005, validation.indentation(0.005, device=device))


# The 2.5 mm lattice costs about 3x the 3.3 mm one (the 3.3 mm row: 486 s wall in the
# serial suite at load 4-5, the suite's longest test), so CI runs the 3.3 mm row, which already shows
# the convergence (at 2 mm deep 1.098 at 5 mm, 1.041 at 3.3 mm), and the 2.5 mm row runs
# when asked: VOXCOL_FULL_VALIDATION=1 pytest tests/test_validation.py -k finer
# (or `voxcol validate indentation`, which prints all three lattices).
FULL_VALIDATION = os.environ.get("VOXCOL_FULL_VALIDATION") == "1"


@pytest.mark.slow
@pytest.mark.parametrize("spacing", [
    0.0033,
    pytest.param(0.0025, marks=pytest.mark.skipif(not FULL_VALIDATION,
                                                  reason="about 260 s of CPU; set VOXCOL_FULL_VALIDATION=1")),
])
def test_flat_punch_on_the_finer_lattices_reproduces_the_readme_table(device, spacing):
    check_against_readme(spacing, validation.indentation(spacing, device=device))


def test_surface_rule_setup_follows_the_stiffness_rule_and_rests_the_punch_on_the_slab():
    """The surface rule's punch starts 5 % of a spacing above the slab (it rests on it,
    not a radius above: driving it as the line rule's left it short of contact, zero
    force), with k = 2 E h^2 / delta, so the most loaded vertex (about 3x the mean
    pressure at 2 mm, 0.16 E) stays outside: 3 * 0.16 E h^2 < k delta / 2."""
    h, e = 0.005, 1.0e4
    s = validation.contact_setup("surface", h, e)
    assert (s["eliminator"], s["standoff"], s["start"], s["radius"]) == ("surface", 0.0, 0.05 * h, h)
    assert s["stiffness"] == pytest.approx(2 * e * h * h / s["thickness"], rel=1e-12)
    assert 3 * 0.16 * e * h * h < s["stiffness"] * s["thickness"] / 2
    # the punch's own vertices on the slab's triangles act within half the thickness
    # (as in the bundled scenes), and hold the same load: 0.48 E h^2 < 0.5 E h^2
    assert s["a_thickness"] == 0.5 * s["thickness"]
    assert 3 * 0.16 * e * h * h < s["stiffness"] * s["a_thickness"] / 2
    line = validation.contact_setup("line", h, e)  # as before the option: r = h, 5 E h, 1.05 r
    assert (line["radius"], line["stiffness"], line["start"], line["standoff"]) == (h, 5 * e * h, 1.05 * h, h)
    with pytest.raises(ValueError, match="rule must be one of"):
        validation.contact_setup("plane3", h, e)


# README, "Validation against a published solution", the surface rule's table (load
# steps solved to equilibrium): (depth [mm], ratio) per spacing [m].
SURFACE_README_TABLE = {
    0.005: [(0.668, 1.143), (1.159, 1.189), (2.148, 1.180)],
    0.0033: [(0.665, 1.057), (1.156, 1.091), (2.141, 1.090)],
    0.0025: [(0.666, 1.027), (1.156, 1.060), (2.142, 1.055)],
}


def check_surface_rows(spacing, points):
    # README: within +-10 % from a/h = 3 (3.3 mm) on; at 5 mm (a/h = 2) 1.14-1.19
    check_against_readme(spacing, points, SURFACE_README_TABLE, within_10_percent=spacing < 0.005)


def test_surface_rule_punch_at_the_coarsest_lattice_reproduces_the_readme_rows(device):
    """The surface rule at 5 mm, three depths, each a load step to equilibrium (about
    5 s). Each jump of the punch (up to 1.2 mm) passes the detection margin: the load
    step is recomputed with a wider one, as a frame of a run is, so no slab vertex is
    left deeper inside the punch than the band finds (measured margin growths: 1)."""
    points = validation.indentation(0.005, rule="surface", device=device)
    check_surface_rows(0.005, points)


@pytest.mark.slow
def test_surface_rule_hold_ends_where_the_equilibrium_solve_does(device):
    """The surface rule at 5 mm, 1 mm deep, two ways: implicit steps through the 0.1 s
    ramp and the 0.25 s hold (about 50 s here), and one load step solved to
    equilibrium: the same slab state, reached independently. The excess over Sneddon +
    Hayes is the first ring of slab vertices outside the rim (r = 1.12 a), dragged
    towards the punch's depth by the punch's rim vertices pressing their triangles; it
    shrinks with the spacing (README: 1.091 at 3.3 mm, 1.060 at 2.5 mm)."""
    (held,) = validation.indentation(0.005, depths=(0.001,), rule="surface", integrator="implicit", device=device)
    (solved,) = validation.indentation(0.005, depths=(0.001,), rule="surface", device=device)
    assert held.depth == pytest.approx(1.1607e-3, rel=2e-3)  # measured 1.1607 mm
    assert held.ratio == pytest.approx(1.1785, abs=0.003)  # measured 1.1785
    # Measured 1.1594 against 1.1607 mm and 1.1888 against 1.1785 (with one thickness
    # both ways, before the punch's vertices had half the slab's: 1.1845 against 1.1844
    # mm, 1.2296 against 1.2301). The hold's end is 0.75 % of the force below the
    # equilibrium's; not the crease blend, which only the load step uses (the hold with
    # it on gives 1.1785 again). What is left: the rim contacts' slower settling or a
    # second resting state of them, within 0.015 of the ratio either way.
    assert solved.depth == pytest.approx(held.depth, rel=2e-3)
    assert solved.ratio == pytest.approx(held.ratio, abs=0.015)


@pytest.mark.slow
@pytest.mark.parametrize("spacing", [0.0033, 0.0025])
def test_surface_rule_punch_on_the_finer_lattices_reproduces_the_readme_rows(device, spacing):
    """12 s and 46 s here. At 2.5 mm the deepest row is the case that read 0.565 mm of
    sinking and a ratio of 1.62 before a load step was recomputed when the punch's jump
    passed the detection margin (slab vertices left inside the punch, beyond the band)."""
    check_surface_rows(spacing, validation.indentation(spacing, rule="surface", device=device))


def test_validate_command_prints_the_surface_rows_and_refuses_a_bad_spacing(capsys):
    """``voxcol validate indentation --rule surface`` (load steps to equilibrium, its
    default integrator): the 5 mm rows as the README's table has them."""
    from voxcol import cli

    assert cli.main(["validate", "indentation", "--rule", "surface", "--spacings", "0.005"]) == 0
    out = capsys.readouterr().out
    assert "load steps to equilibrium" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith("5.00")]
    assert [float(r[-1]) for r in rows] == pytest.approx([r for _, r in SURFACE_README_TABLE[0.005]], abs=0.0015)
    assert cli.main(["validate", "indentation", "--spacings", "0.01"]) == 2
    assert "--spacings: each must be in (0, 0.005]" in capsys.readouterr().err
