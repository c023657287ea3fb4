"""The cell volume term: volume, forces as -dU/dx, balance, and no work on rigid motion."""

import numpy as np
import pytest
import warp as wp

from voxcol import Material
from voxcol.body import hex_volumes
from voxcol.kernels import cells as ck


def perturbed_block(block, device, seed=0):
    body = block((2, 2, 1), 0.01, Material(youngs_modulus=1e4, poisson_ratio=0.45), device=device)
    rng = np.random.default_rng(seed)
    x = body.rest_positions.numpy() + rng.normal(scale=1e-3, size=(body.num_vertices, 3)).astype(np.float32)
    body.positions.assign(x)
    return body


def energies(body, x, device):
    pos = wp.array(x.astype(np.float32), dtype=wp.vec3, device=device)
    e = wp.zeros(body.num_volume_cells, dtype=float, device=device)
    wp.launch(ck.cell_energies, dim=body.num_volume_cells, inputs=[body.cells, pos], outputs=[e], device=device)
    return float(e.numpy().astype(np.float64).sum())


def forces(body, device):
    body.forces.zero_()
    wp.launch(ck.accumulate_cell_volume_forces, dim=body.num_volume_cells, inputs=[body.cells, body.positions],
              outputs=[body.forces], device=device)
    return body.forces.numpy().astype(np.float64)


def kuhn_volumes(x, corners):
    v = np.zeros(len(corners))
    for tet in ((0, 1, 3, 7), (0, 1, 7, 5), (0, 2, 7, 3), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 7, 6)):
        p = x[corners[:, tet]]
        v += np.einsum("ci,ci->c", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6
    return v


def test_kuhn_volume_is_exact_under_affine_maps(block, device):
    body = block((2, 2, 1), 0.01, Material(youngs_modulus=1e4, poisson_ratio=0.45), device=device)
    corners = body.cells.corners.numpy()
    rest = body.rest_positions.numpy().astype(np.float64)
    np.testing.assert_allclose(body.cells.rest_volume.numpy(), hex_volumes(rest, corners), rtol=1e-5)
    a = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.2]])
    x = rest @ a.T
    np.testing.assert_allclose(kuhn_volumes(x, corners), np.linalg.det(a) * hex_volumes(rest, corners), rtol=1e-9)
    # The kernel's volume is the same Kuhn sum: its energy vanishes where V = V0, up to
    # float32 rounding of V/V0 (measured 7.8e-16 J, |V/V0 - 1| ~ 1.2e-7 = 1 ulp; the
    # bound allows 4 ulps in every cell).
    k, v0 = body.cells.modulus.numpy().astype(np.float64), body.cells.rest_volume.numpy().astype(np.float64)
    assert energies(body, rest, device) < (0.5 * k * v0 * (4 * 2.0**-23) ** 2).sum()


def test_forces_are_minus_the_energy_gradient_and_balance(block, device):
    body = perturbed_block(block, device)
    f = forces(body, device)
    x = body.positions.numpy().astype(np.float64)
    rng = np.random.default_rng(1)
    d = rng.normal(size=x.shape)
    eps = 1e-5
    de = (energies(body, x + eps * d, device) - energies(body, x - eps * d, device)) / (2 * eps)
    assert -(f * d).sum() == pytest.approx(de, rel=2e-2, abs=1e-9)
    assert np.abs(f.sum(axis=0)).max() < 1e-6 * np.abs(f).max()
    # No torque either: the term does no work on a rigid rotation.
    torque = np.cross(x - x.mean(axis=0), f).sum(axis=0)
    assert np.abs(torque).max() < 1e-5 * np.abs(f).max()


def test_compressed_cell_pushes_out_and_rest_is_force_free(block, device):
    body = block((1, 1, 1), 0.01, Material(youngs_modulus=1e4, poisson_ratio=0.45), device=device)
    k = body.cells.modulus.numpy()[0]
    assert np.abs(forces(body, device)).max() < 1e-5 * k * 0.01**2  # float32 rounding of V/V0 only
    x = body.rest_positions.numpy()
    body.positions.assign(x * np.array([1.0, 1.0, 0.8], dtype=np.float32))
    f = forces(body, device)
    top = x[:, 2] > 0.005
    assert np.all(f[top, 2] > 0) and np.all(f[~top, 2] < 0)
