"""The Collision facade: contacts, capacity overflow and regrowth, stability, and physics."""

import logging

import numpy as np
import pytest

from voxcol import Material
from voxcol.collision import ELIMINATORS, Collision, CollisionDetector, CollisionEliminator
from voxcol.lattice import slab

SOFT = Material(youngs_modulus=3e3, density=1000.0)
H = 0.01


def _pair(device):
    a = slab((0.05, 0.05, 0.02), H, SOFT, name="a", device=device)
    b = slab((0.03, 0.03, 0.02), H / 2, SOFT, center=(0.0013, 0.0021, 0.0185), fix_bottom=False, name="b",
             device=device)
    return a, b


def _forces(col):
    for body in (col.body_a, col.body_b):
        body.forces.zero_()
    col.apply()
    return col.contact_force_a.numpy().copy(), col.contact_force_b.numpy().copy()


def test_contacts_are_readable_and_match_find_contacts(device):
    from voxcol.collision import find_contacts

    a, b = _pair(device)
    col = Collision(a, b, 0.7 * H, stiffness=100.0, check_radius=False)
    assert isinstance(col.detector, CollisionDetector)
    assert isinstance(col.eliminator, CollisionEliminator)
    col.apply()
    pairs, dist = col.contacts()
    assert col.num_contacts == len(pairs) == len(dist) > 0
    xa, xb = a.positions_np(), b.positions_np()
    np.testing.assert_allclose(dist, np.linalg.norm(xa[pairs[:, 0]] - xb[pairs[:, 1]], axis=1), rtol=1e-5)
    assert np.all(dist < 0.7 * H)
    assert set(pairs[:, 0]) <= set(a.surface_vertices_np) and set(pairs[:, 1]) <= set(b.surface_vertices_np)
    # The same pairs as the standalone function on the surface vertices.
    sa, sb = a.surface_vertices_np, b.surface_vertices_np
    ref = find_contacts(xa[sa], xb[sb], 0.7 * H, device=device)
    ref = np.stack([sa[ref[:, 0]], sb[ref[:, 1]]], axis=1)
    assert sorted(map(tuple, pairs.tolist())) == sorted(map(tuple, ref.tolist()))


# The surface rule keeps no pair list, so it has no capacity to overflow; its own
# frame redo (the detection margin) is tested in test_surface_contact.py.
@pytest.mark.parametrize("eliminator", [e for e in ELIMINATORS if e != "surface"])
def test_overflow_grows_capacity_and_recomputes_the_same(eliminator, device, caplog):
    a, b = _pair(device)
    right = Collision(a, b, 0.7 * H, stiffness=100.0, eliminator=eliminator, check_radius=False)
    small = Collision(a, b, 0.7 * H, stiffness=100.0, eliminator=eliminator, capacity=3, check_radius=False)
    fa_ref, fb_ref = _forces(right)
    assert not right.check_overflow()
    _forces(small)
    with caplog.at_level(logging.INFO, logger="voxcol.collision"):
        assert small.check_overflow()
    assert "overflowed" in caplog.text
    assert small.detector.capacity >= right.num_contacts
    q = small.detector.capacity // 3
    assert small.detector.capacity % 3 == 0 and q & (q - 1) == 0  # 3 doubled: 3 * 2^k
    fa, fb = _forces(small)  # the recomputed frame
    assert not small.check_overflow()
    np.testing.assert_array_equal(np.sort(small.contacts()[0], axis=0), np.sort(right.contacts()[0], axis=0))
    np.testing.assert_allclose(fa, fa_ref, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(fb, fb_ref, rtol=1e-5, atol=1e-9)


def most_partners(col):
    """The most contacts any one vertex takes part in, by brute force over the surfaces."""
    a, b = col.body_a, col.body_b
    xa, xb = a.positions_np()[a.surface_vertices_np], b.positions_np()[b.surface_vertices_np]
    near = np.linalg.norm(xa[:, None] - xb[None], axis=2) < col.radius
    return int(max(near.sum(axis=0).max(), near.sum(axis=1).max()))


def test_stability_stiffness(device):
    a, b = _pair(device)
    col = Collision(a, b, 0.7 * H, stiffness=250.0, check_radius=False)
    k, partners = col.stability_stiffness()
    # "line" in radius mode: the finer lattice (h_B = 5 mm) holds about pi (r/h_B)^2 =
    # 6.2 vertices within r = 7 mm of a point, so 7, and one more for where a surface
    # folds: 8. The pair's surfaces overlap by 1.5 mm and the most partners any vertex
    # has is 7 (an A vertex under B's bottom face).
    assert k == 250.0 and partners == 8
    assert most_partners(col) == 7 <= partners
    wide = Collision(a, b, 1.5 * H, stiffness=250.0)
    assert wide.stability_stiffness()[1] == 1 + 29  # pi * 3^2 = 28.3 -> 29, plus one


@pytest.mark.xfail(strict=True, reason="found while tightening: at r = 3 h_B a vertex under B's edge sees B's bottom "
                   "and side faces (40 partners; 37 with the bodies apart) but partner_estimate gives 30, so the "
                   "stability bound is not conservative there")
def test_partner_estimate_bounds_the_contacts_at_a_wide_radius(device):
    a, b = _pair(device)
    wide = Collision(a, b, 1.5 * H, stiffness=250.0)
    assert most_partners(wide) <= wide.stability_stiffness()[1]


@pytest.mark.parametrize("kwargs, word", [
    ({"radius": 0.0}, "radius"), ({"mode": "box"}, "mode"), ({"capacity": 0}, "capacity"),
    ({"capacity": 2.5}, "capacity"), ({"voxel_size": -1.0}, "voxel_size"), ({"growth": "x"}, "growth"),
])
def test_collision_validates(kwargs, word, device):
    a, b = _pair(device)
    args = {"radius": 0.007, "stiffness": 1.0, **kwargs}
    radius = args.pop("radius")
    with pytest.raises(ValueError, match=word):
        Collision(a, b, radius, **args)
    with pytest.raises(ValueError, match="body_b"):
        Collision(a, "b", 0.007, stiffness=1.0)
    with pytest.raises(ValueError, match="two different"):
        Collision(a, a, 0.007, stiffness=1.0)


@pytest.mark.parametrize("eliminator", ELIMINATORS)
def test_block_settles_on_slab_with_its_weight(eliminator, device):
    """A soft block lies on a fixed slab under gravity: the contact carries its weight."""
    from voxcol.simulator import Simulator

    stiff = Material(youngs_modulus=3e4, density=1000.0)
    r = 1.0 * H
    base = slab((0.06, 0.06, 0.02), H, stiff, name="base", device=device)
    # r = h: with a smaller radius a vertex over the middle of a slab cell (h/sqrt(2)
    # from its corners) meets only sideways line forces and slips through. Offset
    # sideways so the block's vertices are not over the slab's; its bottom
    # starts just outside the contact shell
    block = slab((0.03, 0.03, 0.02), H, stiff, center=(0.0031, 0.0022, 0.02 + r), fix_bottom=False,
                 name="block", device=device)
    weight = block.total_mass * 9.81
    col = Collision(base, block, r, stiffness=200.0, damping=0.05, eliminator=eliminator, check_radius=False)
    probe = Simulator([base, block], [col], dt=1e-4, damping=30.0, check_stability=False)
    dt = 0.5 * probe.stability_limit().dt_max
    sim = Simulator([base, block], [col], dt=dt, damping=30.0)
    steps = int(0.7 / dt)
    sim.step(steps)
    assert not col.check_overflow()
    totals = []
    for _ in range(20):
        sim.step(1)
        totals.append(col.total_contact_force()[1])
    total = np.mean(totals, axis=0)
    # Measured (line / plane3 / normal; 1 and 2 threads within 5e-6 of W): the contacts
    # carry the weight to 2e-6 / 7e-4 / 5e-5 of W, sideways 1e-5 / 6.5e-4 / 1.5e-4 of W,
    # with the block at rest to 9e-6 / 2.3e-4 / 6e-5 m/s. Tolerances: about 3x the worst.
    assert abs(total[2] - weight) < 2e-3 * weight, (total, weight)
    assert np.abs(total[:2]).max() < 2e-3 * weight
    assert np.abs(block.velocities.numpy()).max() < 1e-3
    # The block rests on the contact shell, nowhere below the slab's top: its lowest
    # vertex measured 0.69 h (line) and 0.91 h (plane3, normal) above it; the pairs are
    # pressed 0.003 h / 0.022 h / 0.021 h into the shell of radius r = h.
    xb = block.positions_np()
    if eliminator == "surface":
        # No pair list and no shell: the block's vertices rest within the thickness,
        # none past A's surface (k delta / 2 = 0.02 N per vertex holds the 0.011 N each carries);
        # measured the lowest 0.21 delta above it, the weight carried to 1.6e-4 of W,
        # sideways 4.5e-4 of W, at rest to 2.1e-4 m/s, with the base's vertices at
        # their default half thickness (one thickness both ways: 0.31 delta, 1.5e-4,
        # 3.2e-4, 1.3e-4 m/s).
        d = col.eliminator.hits()["b_on_a"][2]
        assert len(d) and 0.0 < d.min() < col.eliminator.thickness, d.min()
    else:
        assert xb[:, 2].min() > 0.5 * H
        _, dist = col.contacts()
        overlap = r - dist.min()
        assert 0.0 < overlap < 0.04 * H, overlap
