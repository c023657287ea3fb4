"""The voxel grid follows body A: sized for A's reach in the run, regrown when A leaves it.

References: a numpy brute-force pair search, formula (1) evaluated in numpy for the
count of A vertices outside a grid, the expander's capacity V W / P (the ordered
cavity stretched to a sphere on its base) worked out by hand, and a run on a grid that had to regrow against the same run on
a grid sized up front (the same trajectory, to the bit, when no contact is missed).
"""

import logging
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import voxcol
from voxcol import Material
from voxcol.bench.common import VERTEX_RULE
from voxcol.cli import main as cli_main
from voxcol.collision import Collision, Initializer
from voxcol.lattice import slab
from voxcol.runner import advance_frame, frame_snapshot
from voxcol.scene import SceneError
from voxcol.simulator import Simulator

SOFT = Material(youngs_modulus=3e3, density=1000.0)
MINI = Path(__file__).parent / "data" / "mini.toml"
# implant_inflate at 8 mm (a shell 8 mm thick), 5 implicit steps a frame, filled in
# 0.33 s: a frame takes about 1.5 s on 2 busy cores.
COARSE = [*VERTEX_RULE["implant_inflate"],  # plane3, as measured: the grid is the subject
          "bodies.expander.spacing=0.008", "bodies.tissue.spacing=0.008", "simulation.substeps=5",
          "drivers.fill.times=[0.0, 0.02, 0.35]",
          "collisions.pocket.check_radius=false"]  # the 8 mm shell's faces reach 6.44 mm > r: a grid test


def _schedule(top_ml: float) -> str:
    return f"drivers.fill.volumes_ml=[180.0, 180.0, {top_ml!r}]"


def _outside_mask(points, data) -> np.ndarray:
    """Formula (1) in numpy at the anchor of ``points``' box: which lie outside the
    full grid ``data``."""
    p = np.asarray(points, dtype=np.float32)
    x0 = np.float32(0.5) * (p.min(axis=0) + p.max(axis=0))
    ijk = np.floor((p - x0) / np.float32(data.voxel_size)).astype(np.int64) + np.asarray(data.shift)
    return np.any((ijk < 0) | (ijk >= np.asarray(data.dims)), axis=1)


def _outside(points, data) -> int:
    return int(np.count_nonzero(_outside_mask(points, data)))


def _brute(xa, xb, sa, sb, r) -> set:
    d = np.linalg.norm(xa[sa][:, None, :].astype(np.float64) - xb[sb][None, :, :], axis=2)
    i, j = np.nonzero(d < r)
    return set(zip(sa[i].tolist(), sb[j].tolist()))


# -- (a) the bundled expander filled past its nominal volume ------------------------
def test_schedule_beyond_the_sphere_is_refused_at_load():
    # 450 ml * 120 mm / 60 mm = 900 ml: the ordered cavity stretched on its base to a sphere.
    with pytest.raises(SceneError) as e:
        voxcol.load_scene("implant_inflate", overrides=[_schedule(950.0)])
    assert e.value.key == "drivers.fill.volumes_ml"
    assert "950" in e.value.problem and "900.0 ml" in e.value.problem and "\n" not in str(e.value)


def _frames(world, n: int, substeps: int) -> list[int]:
    """Run ``n`` frames; A's vertices outside the grid in each (``a_outside_grid``)."""
    snap = frame_snapshot(world)
    col = world.collisions["pocket"]
    counts = []
    for _ in range(n):
        advance_frame(world, lambda: world.simulator.step(substeps), snap)
        counts.append(col.a_outside_grid)
    return counts


def test_fill_to_near_capacity_never_leaves_the_grid_sized_at_load(device):
    # The ordered cavity stretched to a sphere on its base holds V W / P = 900 ml (the
    # shell's thickness lies outside it); fill it to 95 %.
    capacity = 450.0 * 120.0 / 60.0
    top = float(round(0.95 * capacity))
    scene = voxcol.load_scene("implant_inflate", overrides=COARSE + [_schedule(top)])
    substeps = scene.simulation["substeps"]
    world = scene.build(device)
    col = world.collisions["pocket"]
    lo, hi = col.body_a.bounds()
    h0 = hi[2] - lo[2]
    # The shape model's outer height at 855 ml is 129.8 mm (2 (29.95 mm * 855 / 450
    # + 8 mm)); the base, 135.8 mm (2 (59.9 + 8) mm), is kept.
    assert col.data.extent[2] > 0.125 and col.data.extent[0] < 0.137
    assert _frames(world, 8, substeps) == [0] * 8 and col.grid_growths == 0
    # Measured: 846.6 ml of 855 after 8 frames (the fill lags its target by p/K and the
    # tissue's push), the height 40.0 -> 105.2 mm and the base 135.8 -> 139.8 mm: 3 % on
    # the volume leaves room for the integrator and still proves the shell got near its
    # capacity, where the base starts to widen.
    assert world.expanders["expander"].volume * 1e6 > 0.97 * top
    lo, hi = col.body_a.bounds()
    assert hi[2] - lo[2] > 1.9 * h0

    # Control: on a grid sized for the shell as built, 103 vertices leave it in frame 2,
    # which is then redone on a regrown grid; every pair is found there.
    small = scene.build(device)
    c2 = small.collisions["pocket"]
    as_built = Initializer(c2.radius).build(c2.body_a, c2.body_b)
    c2.detector.set_data(as_built)
    assert as_built.dims[2] < col.data.dims[2]
    counts = _frames(small, 3, substeps)
    assert counts[0] == 0 and counts[1] > 0 and counts[2] == 0 and c2.grid_growths >= 1
    c2.apply()
    xa, xb = c2.body_a.positions.numpy(), c2.body_b.positions.numpy()
    sa, sb = c2.body_a.surface_vertices_np, c2.body_b.surface_vertices_np
    want = _brute(xa, xb, sa, sb, c2.radius)
    # Measured 45 pairs, at z 38 to 57 mm: at 8 mm the pocket cuts through the slab's
    # top, so no tissue lies over the dome (78 mm) that left the grid; the unit test
    # below puts pairs there.
    assert len(want) > 10
    assert set(map(tuple, c2.contacts()[0].tolist())) == want
    assert _outside(xa[sa], c2.data) == 0 and _outside(xa[sa], as_built) > 0


def test_metrics_csv_carries_the_count(tmp_path):
    result = voxcol.run_scene(MINI, usd=tmp_path / "m.usdc", frames=2)
    assert [row["touch.a_outside_grid"] for row in result.metrics] == [0, 0]
    header = (tmp_path / "m.csv").read_text().splitlines()[0].split(",")
    assert "touch.a_outside_grid" in header


# -- (b) A moved out of its grid between frames ----------------------------------------
def _scattered_pair(device):
    a = slab((0.04, 0.04, 0.02), 0.005, SOFT, center=(0.0, 0.0, 0.0), name="a", device=device)
    b = slab((0.03, 0.03, 0.02), 0.005, SOFT, center=(0.004, 0.003, 0.0248), fix_bottom=False, name="b",
             device=device)
    return a, b


def test_a_leaving_its_grid_regrows_it_and_redoes_the_frame(device, caplog):
    a, b = _scattered_pair(device)
    r = 0.005
    col = Collision(a, b, r, stiffness=10.0, check_radius=False)
    sim = Simulator([a, b], [col], dt=1e-4)
    world = SimpleNamespace(simulator=sim, bodies={"a": a, "b": b}, collisions={"ab": col}, drivers={})
    snap = frame_snapshot(world)
    assert advance_frame(world, col.apply, snap) == 0 and col.a_outside_grid == 0
    old = col.data
    # Between frames A spreads 1.6x in x and y about its centre and 2x up in z: its
    # top face now reaches into B, past the grid's top.
    x = a.positions.numpy()
    c = 0.5 * (x.min(axis=0) + x.max(axis=0))
    x = c + (x - c) * np.array([1.6, 1.6, 2.0], np.float32)
    a.positions.assign(x.astype(np.float32))
    sa, sb = a.surface_vertices_np, b.surface_vertices_np
    expected_out = _outside(x[sa], old)
    assert expected_out > 0
    want = _brute(x, b.positions.numpy(), sa, sb, r)
    # Positive control: some of the pairs have their A vertex outside the old grid.
    escaped = set(sa[_outside_mask(x[sa], old)].tolist())
    assert any(i in escaped for i, _ in want)
    with caplog.at_level(logging.INFO, logger="voxcol.collision"):
        redos = advance_frame(world, col.apply, snap)
    assert redos == 1 and col.grid_growths == 1
    assert col.a_outside_grid == expected_out  # the count of the frame as first computed
    assert any("left its voxel grid" in m for m in caplog.messages)
    assert col.data is not old and all(n >= m for n, m in zip(col.data.dims, old.dims))
    assert col.data.num_voxels > old.num_voxels
    pairs, _ = col.contacts()
    assert set(map(tuple, pairs.tolist())) == want
    assert _outside(a.positions.numpy()[sa], col.data) == 0
    # The next frame, at rest on the larger grid, needs no redo and counts nothing.
    assert advance_frame(world, col.apply, snap) == 0 and col.a_outside_grid == 0


def test_half_grid_far_side_is_not_counted_as_left(device):
    a, b = _scattered_pair(device)  # B lies above A: the half grid faces +z
    col = Collision(a, b, 0.005, stiffness=10.0, half=True, check_radius=False)
    col.apply()
    assert int(col.data.dropped.numpy()[0]) > 0  # A's lower half lies outside by design
    assert not col.check_overflow() and col.detector.outside_a == 0 and col.grid_growths == 0
    # Lifting A's top face by 2 cm is a real escape on the side facing B.
    x = a.positions.numpy()
    top = x[:, 2] > x[:, 2].max() - 1e-6
    x[top, 2] += 0.02
    a.positions.assign(x)
    col.apply()
    assert col.check_overflow() and col.detector.outside_a == int(top[a.surface_vertices_np].sum())
    assert col.data.half_axis == 2 and col.data.half_sign == 1


def test_a_grid_over_the_budget_is_an_error_not_a_missed_contact(device):
    from voxcol.collision import GridOverflowError

    a, b = _scattered_pair(device)
    col = Collision(a, b, 0.005, stiffness=10.0, voxel_budget=600, check_radius=False)
    assert col.data.num_voxels <= 600
    col.apply()
    assert not col.check_overflow()
    a.positions.assign(a.positions.numpy() * np.float32(3.0))
    col.apply()
    with pytest.raises(GridOverflowError, match="voxel_budget=600"):
        col.check_overflow()


# -- (c) the refusal message -------------------------------------------------------------
def test_refusal_names_the_key_and_the_volumes(capsys):
    capacity = 450.0 * 120.0 / 60.0  # V W / P = 900 ml
    voxcol.load_scene("implant_inflate", overrides=[_schedule(capacity)])  # just fits
    over = capacity + 0.1
    with pytest.raises(SceneError) as e:
        voxcol.load_scene("implant_inflate", overrides=[_schedule(over)])
    assert e.value.key == "drivers.fill.volumes_ml"
    assert f"{over:g} ml" in e.value.problem and f"{capacity:.1f} ml" in e.value.problem
    assert f"180, 180, {over:g} ml" in e.value.problem
    # The same from the CLI: exit 2, one line on stderr, no traceback, no output file.
    code = cli_main(["run", "implant_inflate", "--frames", "1", "--set", _schedule(over), "-o", "/nonexistent.usdc"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "drivers.fill.volumes_ml" in err
    assert "Traceback" not in err
    # An initial fill cannot go beyond the shape (it is at most the nominal fill, at
    # most the capacity); an order W x P x V that is not one shell is the body's key.
    with pytest.raises(SceneError) as e:
        voxcol.load_scene("implant_inflate", overrides=["bodies.expander.projection_mm=30.0"])
    assert e.value.key == "bodies.expander.fill_volume_ml" and "226.2 ml" in e.value.problem


# -- (d) a path-driven A ----------------------------------------------------------------------
PATH = ["drivers.push.times=[0.0, 0.04, 0.08]",
        "drivers.push.displacements=[[0.0, 0.0, 0.0], [0.02, 0.0, 0.01], [-0.01, 0.0, 0.0]]"]


def test_grid_of_a_path_driven_body_covers_its_path(device):
    scene = voxcol.load_scene(MINI, overrides=PATH)
    world = scene.build(device)
    col = world.collisions["touch"]
    a = col.body_a
    rest = a.positions.numpy().copy()
    s = a.surface_vertices_np
    box = rest[s].max(axis=0) - rest[s].min(axis=0)
    # The box swept: the range of x is 30 mm (-10 to +20), of z 10 mm, of y none.
    np.testing.assert_allclose(col.data.extent, box + [0.03, 0.0, 0.01], atol=1e-9)
    driver = world.drivers["push"]
    top = driver.indices.numpy()
    for t in np.linspace(0.0, 0.08, 17):
        d = driver.path.displacement(t).astype(np.float32)
        for moved in (slice(None), top):  # the whole body, or the top alone with the rest left behind
            x = rest.copy()
            x[moved] += d
            a.positions.assign(x)
            col.apply()
            assert _outside(x[s], col.data) == 0, t
            assert not col.check_overflow() and col.detector.outside_a == 0
    assert col.grid_growths == 0
    # Positive control: a grid sized for the body as built loses the left-behind shape.
    a.positions.assign(rest)
    plain = Collision(a, col.body_b, col.radius, stiffness=10.0, check_radius=False)
    as_built = plain.data
    x = rest.copy()
    x[top] += driver.path.displacement(0.04).astype(np.float32)
    a.positions.assign(x)
    plain.apply()
    assert _outside(x[s], as_built) > 0
    assert plain.check_overflow() and plain.detector.outside_a == _outside(x[s], as_built)
