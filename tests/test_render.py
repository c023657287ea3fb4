"""The headless picture of a frame: it is written, shows the bodies, and its section is
where the geometry says."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from voxcol import Material, lattice
from voxcol.render import read_frame, render, section_segments
from voxcol.usd_writer import UsdWriter

MINI = Path(__file__).parent / "data" / "mini.toml"


def test_section_of_a_triangle_by_a_plane():
    pts = np.array([[0.0, -1.0, 0.0], [2.0, 1.0, 0.0], [0.0, 1.0, 2.0]])
    segs = section_segments(pts, np.array([[0, 1, 2]]), 0.0)
    # y = 0 cuts edges 0-1 at their middle (1, 0) and 2-0 at theirs (0, 1), in (x, z).
    assert segs.shape == (1, 2, 2)
    np.testing.assert_allclose(sorted(map(tuple, segs[0])), [(0.0, 1.0), (1.0, 0.0)])
    # A plane missing the triangle gives no segment.
    assert section_segments(pts, np.array([[0, 1, 2]]), 5.0).shape == (0, 2, 2)


@pytest.fixture
def two_body_usd(tmp_path):
    """A block with a cylinder reaching 3 mm into it (the section shows the overlap), and
    800 Pa on the block's top under the cylinder in frame 1."""
    soft = Material(youngs_modulus=3e3)
    block = lattice.slab((0.04, 0.04, 0.01), 0.005, soft, name="block")
    pusher = lattice.cylinder(0.008, 0.01, 0.004, soft, center=(0.0, 0.0, 0.002), name="pusher")
    path = tmp_path / "two.usda"
    w = UsdWriter(path, [block, pusher], frame_rate=10.0)
    w.write_frame(0)
    rest = block.rest_positions.numpy()
    pressure = np.where(np.linalg.norm(rest[:, :2], axis=1) < 0.008, 800.0, 0.0) * (rest[:, 2] > -1e-9)
    w.write_frame(1, {"block": rest, "pusher": pusher.rest_positions.numpy()}, {"block": pressure})
    w.close()
    return path


def body_pixels(png):
    import matplotlib.image

    img = matplotlib.image.imread(str(png))[:, :, :3]
    # Coloured (not white, not grey: axes, text and grid are grey levels) pixels.
    saturated = img.max(axis=2) - img.min(axis=2) > 0.15
    return img, saturated


def test_render_draws_both_bodies_and_the_section(two_body_usd, tmp_path):
    frame, bodies = read_frame(two_body_usd)
    assert frame == 1 and set(bodies) == {"block", "pusher"}
    assert bodies["block"][2].max() == pytest.approx(800.0)
    out = render(two_body_usd, tmp_path / "two.png")
    img, coloured = body_pixels(out)
    assert img.std() > 0.05  # measured 0.14 (0.21 coloured by displacement); a blank canvas is 0
    h, w = coloured.shape
    # Bodies in the 3D panel (left) and outlines in the section (right): measured 8.6 %
    # and 0.78 % of the halves' pixels (the colour bar alone is about 1 % of the left).
    assert coloured[:, : w // 2].mean() > 0.02
    assert coloured[:, w // 2:].mean() > 0.002
    # Colour by displacement at frame 0 (everything at rest: scale clamps, still drawn).
    img0, coloured0 = body_pixels(render(two_body_usd, tmp_path / "zero.png", frame=0, color="displacement"))
    assert coloured0[:, : w // 2].mean() > 0.02
    with pytest.raises(ValueError, match="no frame 7"):
        render(two_body_usd, tmp_path / "x.png", frame=7)


def test_blank_canvas_fails_the_check(tmp_path):
    """Positive control for the pixel checks above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 5.5))
    fig.savefig(tmp_path / "blank.png")
    plt.close(fig)
    img, coloured = body_pixels(tmp_path / "blank.png")
    assert img.std() == 0.0 and coloured.mean() == 0.0


def test_cli_refuses_a_frame_the_run_will_not_reach(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "voxcol", "run", str(MINI), "-o", str(tmp_path / "m.usdc"),
                           "--render", str(tmp_path / "m.png"), "--render-frame", "9"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "voxcol: error: --render-frame: the run writes frames 0..4, got 9"
    assert list(tmp_path.iterdir()) == []
