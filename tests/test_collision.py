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


@pytest.mark.parametrize("eliminator", ELIMINATORS)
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


def test_stability_stiffness(device):
    a, b = _pair(device)
    k, partners = Collision(a, b, 0.7 * H, stiffness=250.0, check_radius=False).stability_stiffness()
    assert k == 250.0 and partners >= 2
    k2, p2 = Collision(a, b, 1.5 * H, stiffness=250.0).stability_stiffness()
    assert p2 > partners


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
    assert abs(total[2] - weight) < 0.02 * weight, (total, weight)
    assert np.abs(total[:2]).max() < 0.02 * weight
    # penetration: how far the block's bottom went below the slab's top, and how
    # far into the contact shell of radius r the pairs are pressed
    xb = block.positions_np()
    penetration = 0.0 - xb[:, 2].min()
    assert penetration < 0.25 * H
    _, dist = col.contacts()
    overlap = r - dist.min()
    assert overlap < 0.25 * H, overlap
    assert np.abs(block.velocities.numpy()).max() < 0.01
