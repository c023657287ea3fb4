"""Penalty forces: Newton's third law, directions out of body A, damping and friction."""

import numpy as np
import pytest

from voxcol import Material
from voxcol.collision import ELIMINATORS, Collision
from voxcol.lattice import slab

SOFT = Material(youngs_modulus=3e3, density=1000.0)
H = 0.01


def _base(device):
    return slab((0.04, 0.04, 0.02), H, SOFT, center=(0.0, 0.0, 0.0), name="a", device=device)


def _cube(device, center_top, size=H):
    return slab((size, size, size), size, SOFT, center=center_top, fix_bottom=False, name="b", device=device)


def _apply(col):
    for body in (col.body_a, col.body_b):
        body.forces.zero_()
    col.apply()
    return col.contact_force_a.numpy().astype(np.float64), col.contact_force_b.numpy().astype(np.float64)


@pytest.mark.parametrize("eliminator", ELIMINATORS)
@pytest.mark.parametrize("mode", ["radius", "voxel"])
def test_contact_forces_sum_to_zero(eliminator, mode, device):
    a = _base(device)
    b = slab((0.025, 0.02, 0.02), H / 2, SOFT, center=(0.0013, 0.0021, 0.0197), fix_bottom=False, name="b",
             device=device)
    rng = np.random.default_rng(1)
    b.velocities.assign(rng.normal(0, 0.05, (b.num_vertices, 3)).astype(np.float32))
    col = Collision(a, b, 0.6 * H, stiffness=500.0, damping=0.3, friction=0.4, mode=mode, eliminator=eliminator,
                    check_radius=False)
    fa, fb = _apply(col)
    assert col.num_contacts > 0
    total = fa.sum(axis=0) + fb.sum(axis=0)
    scale = np.abs(fb).sum()
    assert scale > 0
    assert np.abs(total).max() < 1e-5 * scale
    # what went into the bodies' force accumulators is exactly the recorded contact force
    np.testing.assert_allclose(a.forces.numpy(), fa, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(b.forces.numpy(), fb, rtol=1e-6, atol=1e-9)
    # only surface vertices carry contact forces
    inner_b = np.setdiff1d(np.arange(b.num_vertices), b.surface_vertices_np)
    assert np.all(fb[inner_b] == 0.0)


def test_normal_pushes_a_vertex_inside_a_outwards_where_line_pushes_it_in(device):
    a = _base(device)
    # B's bottom vertices sit 0.2 h inside A's top face, 0.3 h and 0.1 h off an A vertex
    b = _cube(device, center_top=(0.003 + H / 2, 0.001 + H / 2, 0.8 * H))
    zb = b.positions.numpy()[:, 2]
    bottom = np.flatnonzero(np.isclose(zb, -0.2 * H))
    assert len(bottom) == 4
    for eliminator, sign in (("normal", 1.0), ("plane3", 1.0), ("line", -1.0)):
        col = Collision(a, b, 0.6 * H, stiffness=1000.0, eliminator=eliminator, check_radius=False)
        fa, fb = _apply(col)
        fz = fb[bottom, 2]
        inside = bottom[np.isclose(b.positions.numpy()[bottom, 0] - 0.003, 0.0, atol=1e-6)
                        & np.isclose(b.positions.numpy()[bottom, 1] - 0.001, 0.0, atol=1e-6)]
        assert len(inside) == 1
        # The vertex nearest to its partner: the line from the A vertex points
        # down into A, the normal up and out.
        assert sign * fb[inside[0], 2] > 0, eliminator
        if eliminator != "line":
            assert np.all(fz > 0), eliminator
            # depth 0.2 h inside: overlap r + 0.2 h, force k (0.6 + 0.2) h along +z
            np.testing.assert_allclose(fb[inside[0]], [0, 0, 1000.0 * 0.8 * H], rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("side", [(1, 0, 0), (0, -1, 0), (0, 0, 1)])
def test_plane3_normals_point_out_of_a(side, device):
    a = _base(device)  # spans x, y in [-0.02, 0.02], z in [-0.02, 0]
    s = np.array(side, float)
    axis = int(np.flatnonzero(s)[0])
    # a cube of edge h/2 centred 0.13 h and 0.17 h off an A vertex along the face,
    # its inner face 0.15 h inside A
    centre = np.array([0.0013, 0.0017, -0.01 + 0.0013])
    centre[axis] = s[axis] * ({0: 0.02, 1: 0.02, 2: 0.0}[axis] + 0.1 * H)
    b = slab((H / 2, H / 2, H / 2), H / 2, SOFT, center=centre + [0.0, 0.0, H / 4], fix_bottom=False, name="b",
             device=device)
    col = Collision(a, b, 0.8 * H, stiffness=1000.0, eliminator="plane3", check_radius=False)
    fa, fb = _apply(col)
    touched = np.flatnonzero(np.linalg.norm(fb, axis=1) > 0)
    assert len(touched) >= 2
    directions = fb[touched] / np.linalg.norm(fb[touched], axis=1, keepdims=True)
    assert np.all(directions @ s > 0.9)
    assert np.all(fa[np.linalg.norm(fa, axis=1) > 0] @ s < 0)


def test_damping_acts_on_approach_only(device):
    a = _base(device)
    b = _cube(device, center_top=(0.003 + H / 2, 0.001 + H / 2, 0.8 * H))
    col = Collision(a, b, 0.6 * H, stiffness=1000.0, damping=2.0, eliminator="normal", check_radius=False)
    still = _apply(col)[1].sum(axis=0)
    b.velocities.fill_(0.0)
    b.velocities.assign(np.tile([0.0, 0.0, -0.1], (b.num_vertices, 1)).astype(np.float32))
    approach = _apply(col)[1].sum(axis=0)
    b.velocities.assign(np.tile([0.0, 0.0, 0.1], (b.num_vertices, 1)).astype(np.float32))
    separate = _apply(col)[1].sum(axis=0)
    contacts = int((col.detector.nearest() >= 0).sum())
    np.testing.assert_allclose(approach[2] - still[2], contacts * 2.0 * 0.1, rtol=1e-3)
    np.testing.assert_allclose(separate, still, rtol=1e-6)


def test_friction_opposes_slip_and_is_bounded(device):
    a = _base(device)
    b = _cube(device, center_top=(0.003 + H / 2, 0.001 + H / 2, 0.8 * H))
    col = Collision(a, b, 0.6 * H, stiffness=1000.0, friction=0.5, slip_speed=1e-3, eliminator="normal",
                    check_radius=False)
    b.velocities.assign(np.tile([0.2, 0.0, 0.0], (b.num_vertices, 1)).astype(np.float32))
    f = _apply(col)[1].sum(axis=0)
    assert f[0] < 0
    assert -f[0] <= 0.5 * f[2] * (1 + 1e-6)
    assert -f[0] > 0.49 * f[2]  # well above the slip speed: full Coulomb
    np.testing.assert_allclose(f[1], 0.0, atol=1e-9)


@pytest.mark.parametrize("kwargs, word", [
    ({"stiffness": 0.0}, "stiffness"), ({"stiffness": 1.0, "damping": -1.0}, "damping"),
    ({"stiffness": 1.0, "friction": -0.1}, "friction"), ({"stiffness": 1.0, "slip_speed": 0.0}, "slip_speed"),
    ({"stiffness": 1.0, "eliminator": "sphere"}, "eliminator"), ({"stiffness": float("inf")}, "stiffness"),
])
def test_penalty_arguments_are_validated(kwargs, word, device):
    a = _base(device)
    b = _cube(device, center_top=(0.0, 0.0, 0.01))
    with pytest.raises(ValueError, match=word):
        Collision(a, b, 0.006, **kwargs)
