"""The expander's shape model: the order W x P x V is the fluid's shape at the nominal
fill (voxcol.scene.expander_shape; README: the expander's shape).

References: the ellipsoid's volume 4/3 pi a b c by hand, the order's aspect W : P, and
the cavity volume of the built lattice summed in float64 from its triangles.
"""

import math

import numpy as np
import pytest

import voxcol
from voxcol import lattice
from voxcol.body import signed_volume
from voxcol.cli import main as cli_main
from voxcol.scene import SceneError, expander_capacity_ml, expander_order_volume_ml, expander_shape

ML, MM = 1e-6, 1e-3


def order(projection_mm=60.0, fill_volume_ml=450.0, initial_fill_ml=180.0, base_width_mm=120.0):
    return voxcol.load_scene("implant_inflate", overrides=[
        f"bodies.expander.projection_mm={projection_mm!r}", f"bodies.expander.fill_volume_ml={fill_volume_ml!r}",
        f"bodies.expander.initial_fill_ml={initial_fill_ml!r}", f"bodies.expander.base_width_mm={base_width_mm!r}",
        f"drivers.fill.volumes_ml=[{initial_fill_ml!r}, {initial_fill_ml!r}, {fill_volume_ml!r}]",
    ]).config["bodies"]["expander"]


def cavity(b, volume_ml=None):
    axes, t = expander_shape(b, volume_ml)
    return axes - t


@pytest.mark.parametrize("projection_mm", [50.0, 60.0])
def test_the_nominal_fill_has_the_ordered_aspect_and_holds_the_ordered_volume(projection_mm):
    b = order(projection_mm)
    a, a2, c = cavity(b, b["fill_volume_ml"])
    assert a == a2
    # 4/3 pi A^2 C is the nominal fill, to rounding (measured 1e-16 relative).
    assert 4.0 / 3.0 * math.pi * a * a * c / ML == pytest.approx(450.0, rel=1e-12)
    assert (2 * c) / (2 * a) == pytest.approx(projection_mm / 120.0, rel=1e-12)
    # 120 x 60 holds 2/3 pi 60^2 60 mm^3 = 452.4 ml: the bundled order is within 0.2 %
    # of its own shape (s = 0.998); 120 x 50 holds 377.0 ml, so s = 1.061.
    s = 2 * a / (120.0 * MM)
    assert s ** 3 == pytest.approx(450.0 / expander_order_volume_ml(b), rel=1e-12)
    assert expander_order_volume_ml(order(60.0)) == pytest.approx(452.389, abs=1e-3)


def test_below_and_above_the_nominal_fill_the_base_is_kept_and_the_height_follows_the_volume():
    b = order()
    a0, _, c0 = cavity(b, 450.0)
    for v in (180.0, 300.0, 600.0, 900.0):
        a, _, c = cavity(b, v)
        assert a == a0 and c == pytest.approx(c0 * v / 450.0, rel=1e-12)
        assert 4.0 / 3.0 * math.pi * a * a * c / ML == pytest.approx(v, rel=1e-12)
    # At the capacity V W / P the cavity is a sphere on its base.
    assert expander_capacity_ml(b) == 900.0
    a, _, c = cavity(b, 900.0)
    assert c == pytest.approx(a, rel=1e-12)
    # Built at the initial fill: the lattice's outer surface is the cavity's plus t.
    axes, t = expander_shape(b)
    np.testing.assert_allclose(axes - t, cavity(b, 180.0), rtol=0, atol=0)
    assert t == 0.004


def test_the_built_shell_holds_the_fill_it_is_built_at():
    b = order(initial_fill_ml=450.0)
    axes, t = expander_shape(b)
    body = lattice.ellipsoid(tuple(axes), b["spacing"], voxcol.Material(youngs_modulus=3e5), shell_layers=1,
                             shell_thickness=t, device="cpu")
    x = body.positions.numpy().astype(np.float64)
    held = abs(signed_volume(x, lattice.cavity_triangles(body))) / ML
    # Measured 449.18 ml (-0.18 %: the mapped lattice's flat faces are chords of the
    # ellipsoid). 1 % leaves room for other cell counts and is well inside what a model
    # off by its shell would miss (the cavity less a 4 mm shell: -25 %).
    assert held == pytest.approx(450.0, rel=0.01)
    lo, hi = x.min(axis=0), x.max(axis=0)
    np.testing.assert_allclose(hi - lo, 2 * axes, rtol=1e-5)


def test_the_projection_shapes_the_shell_as_built():
    tall, flat = expander_shape(order(60.0))[0], expander_shape(order(50.0))[0]
    # At 180 ml: 127.8 x 32.0 mm against 135.3 x 29.2 mm (the lower order is wider, to
    # hold 450 ml at the nominal fill with its aspect).
    assert flat[0] > tall[0] + 0.003 and flat[2] < tall[2] - 0.001


@pytest.mark.parametrize("override, key, words", [
    ("bodies.expander.projection_mm=30.0", "bodies.expander.fill_volume_ml", ["450 ml", "226.2 ml", "181.0 to 282.7"]),
    ("bodies.expander.fill_volume_ml=600.0", "bodies.expander.fill_volume_ml", ["600 ml", "452.4 ml"]),
    ("bodies.expander.projection_mm=130.0", "bodies.expander.projection_mm", ["130", "base_width_mm (120)"]),
])
def test_an_order_that_is_not_one_shell_is_refused(override, key, words, capsys, tmp_path):
    with pytest.raises(SceneError) as e:
        voxcol.load_scene("implant_inflate", overrides=[override])
    assert e.value.key == key and all(w in e.value.problem for w in words), e.value.problem
    out = tmp_path / "x.usdc"
    code = cli_main(["run", "implant_inflate", "--frames", "1", "--set", override, "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and key in err and "Traceback" not in err
    assert not out.exists()
    # The bounds of the range are built: 0.8 and 1.25 times 452.4 ml.
    for v in (0.8 * 452.389 + 0.01, 1.25 * 452.389 - 0.01):
        voxcol.load_scene("implant_inflate", overrides=[f"bodies.expander.fill_volume_ml={v!r}"])
