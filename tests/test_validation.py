"""The lattice against a published solution: a flat punch on a bonded layer."""

import pytest

from voxcol.bench import validation


def test_hayes_kappa_interpolates_the_table():
    assert validation.hayes_kappa(0.30) == pytest.approx(1.207)
    assert validation.hayes_kappa(0.35) == pytest.approx(1.218)
    assert validation.hayes_kappa(0.25) == pytest.approx(1.196)


def test_sneddon_force_is_linear_in_depth_and_modulus():
    f = validation.sneddon_hayes_force(0.01, 1e4, 0.001)
    assert f == pytest.approx(2 * 0.01 * 1e4 * 0.001 / (1 - 0.25**2) * 1.196)
    assert validation.sneddon_hayes_force(0.01, 2e4, 0.002) == pytest.approx(4 * f)


def test_flat_punch_reaction_matches_sneddon_with_the_layer_correction(device):
    (point,) = validation.indentation(0.005, depths=(0.001,), device=device)
    assert point.depth == pytest.approx(0.001, rel=0.1)  # the surface under the punch sank as driven
    assert point.ratio == pytest.approx(1.0, abs=0.2)
