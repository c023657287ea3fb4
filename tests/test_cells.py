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
    # Measured 1.6e-4 (seeds 1, 2: 3e-6, 4.3e-4): the float32 energies' rounding in the
    # difference quotient; 2e-3 is 5x the worst.
    assert -(f * d).sum() == pytest.approx(de, rel=2e-3, abs=1e-9)
    assert np.abs(f.sum(axis=0)).max() < 1e-6 * np.abs(f).max()  # measured 7.6e-8 (seeds: up to 1.4e-7)
    # No torque either: the term does no work on a rigid rotation.
    torque = np.cross(x - x.mean(axis=0), f).sum(axis=0)
    assert np.abs(torque).max() < 1e-7 * np.abs(f).max()  # measured 1.4e-9 (float32 forces)


def test_compressed_cell_pushes_out_and_rest_is_force_free(block, device):
    body = block((1, 1, 1), 0.01, Material(youngs_modulus=1e4, poisson_ratio=0.45), device=device)
    k = body.cells.modulus.numpy()[0]
    assert np.abs(forces(body, device)).max() < 1e-5 * k * 0.01**2  # float32 rounding of V/V0 only
    x = body.rest_positions.numpy()
    body.positions.assign(x * np.array([1.0, 1.0, 0.8], dtype=np.float32))
    f = forces(body, device)
    top = x[:, 2] > 0.005
    assert np.all(f[top, 2] > 0) and np.all(f[~top, 2] < 0)
    # README: energy K_v V0 (V/V0 - 1)^2 / 2, K_v = E/(3(1 - 2 nu)) - E_s/1.5 with the
    # springs' E_s = E/(0.8 (1 + nu)) (voxcol/materials.py's derivation, typed in here).
    e, nu = 1e4, 0.45
    k_v = e / (3 * (1 - 2 * nu)) - e / (0.8 * (1 + nu)) / 1.5
    assert k == pytest.approx(k_v, rel=1e-6)  # float32 modulus
    energy = energies(body, x.astype(np.float64) * np.array([1.0, 1.0, 0.8]), device)
    assert energy == pytest.approx(k_v * 0.01**3 * (0.8 - 1.0) ** 2 / 2, rel=1e-5)  # measured 5e-7


def test_cells_with_warped_faces_are_force_free_at_rest(hex_mesh, device):
    # A mesh body's relaxed cells have non-planar faces, where the Kuhn split the kernel
    # sums and a face triangulation give different volumes: the rest volume must be the
    # kernel's, or the cell pushes at rest. Every vertex of 2 x 2 x 2 cubes of 10 mm moved
    # by up to 1.5 mm: no face stays planar, no cell folds.
    from voxcol import Body

    x, cells = hex_mesh((2, 2, 2), 0.01)
    x = x + np.random.default_rng(3).uniform(-1.5e-3, 1.5e-3, size=x.shape)
    body = Body.from_hex_mesh(x, cells, Material(youngs_modulus=1e4, poisson_ratio=0.45), spacing=0.01,
                              device=device)
    rest = body.rest_positions.numpy().astype(np.float64)
    k, v0 = body.cells.modulus.numpy().astype(np.float64), body.cells.rest_volume.numpy().astype(np.float64)
    # The control: a face triangulation's volume is not the Kuhn sum on these cells
    # (measured up to 6.0 % apart), so the test can tell which one the rest volume is.
    assert np.abs(hex_volumes(rest, body.cells.corners.numpy()) / kuhn_volumes(rest, body.cells.corners.numpy()) - 1).max() > 1e-3
    # As the cube's (test_compressed_cell_pushes_out_and_rest_is_force_free): float32
    # rounding of V/V0 only: measured 1.1e-7 k h^2; with the face triangulation's V0 (before), 0.058 k h^2.
    assert np.abs(forces(body, device)).max() < 1e-5 * k.max() * 0.01**2
    assert energies(body, rest, device) < (0.5 * k * v0 * (4 * 2.0**-23) ** 2).sum()


# -- the README's claim: the volume term keeps a deep press from folding cells ----------
def corner_jacobians(x, cells):
    """Signed volume spanned by the three cell edges at each of the 8 corners (C, 8):
    positive for a right-handed, unfolded corner (numpy, bit corner order)."""
    c = x[cells]
    dets = []
    for b in range(8):
        e = [c[:, b ^ bit] - c[:, b] for bit in (1, 2, 4)]
        parity = (-1) ** ((b & 1) + (b >> 1 & 1) + (b >> 2 & 1))  # mirrored axes at odd corners
        dets.append(parity * np.einsum("ci,ci->c", e[0], np.cross(e[1], e[2])))
    return np.stack(dets, axis=1)


def deep_press(nu, device):
    """The bundled cylinder_press (10.5 mm into the 30 mm layer at 2.5 mm spacing, held,
    lifted), scaled down to a 50 mm wide slab with linear fat, the tissue at Poisson
    ratio ``nu``. Returns (cells with a folded corner, per frame; cells whose volume is
    not positive at the end; largest sinking of the top at the end [m])."""
    from voxcol.runner import advance_frame, frame_snapshot
    from voxcol.scene import load_scene

    from voxcol.bench.common import VERTEX_RULE

    scene = load_scene("cylinder_press", overrides=[
        *VERTEX_RULE["cylinder_press"],  # the line rule, as measured (the cells are the subject)
        "bodies.tissue.size=[0.05, 0.05, 0.03]", "materials.fat.law=\"linear\"",
        f"materials.skin.poisson_ratio={nu}", f"materials.fat.poisson_ratio={nu}"])
    world = scene.build(device)
    sim, tissue = world.simulator, world.bodies["tissue"]
    substeps = scene.simulation["substeps"]
    snap = frame_snapshot(world)
    cells = tissue.cells_np
    folded = []
    for _ in range(scene.simulation["frames"]):
        advance_frame(world, lambda: sim.step(substeps), snap)
        x = tissue.positions.numpy().astype(np.float64)
        folded.append(int(np.any(corner_jacobians(x, cells) <= 0.0, axis=1).sum()))
    rest = tissue.rest_positions.numpy().astype(np.float64)
    top = tissue.vertex_sets["top"]
    return folded, int((hex_volumes(x, cells) <= 0.0).sum()), float((rest[top, 2] - x[top, 2]).max())


def test_corner_jacobians_see_a_folded_cell():
    h = 0.01
    x = np.array([[(b & 1) * h, (b >> 1 & 1) * h, (b >> 2 & 1) * h] for b in range(8)])
    cells = np.arange(8)[None]
    np.testing.assert_allclose(corner_jacobians(x, cells), h**3, rtol=1e-12)  # a cube: h^3 at every corner
    x[0] = (0.6 * h, 0.6 * h, 0.6 * h)  # corner 0 pushed through the cell's middle
    j = corner_jacobians(x, cells)[0]
    assert j[0] < 0.0 and np.all(np.delete(j, 0) > 0.0)  # only that corner folds


@pytest.mark.slow
def test_deep_press_folds_cells_with_springs_alone_and_none_with_the_volume_term(device):
    """README, "Springs and the rule from E to k": the volume term keeps cells from
    folding inside out (about 6 s of CPU each). Measured with springs alone (nu = 0.25):
    cells fold from frame 21 on (the hold at 10.5 mm; 180 at most), and after the lift
    114 cells have a non-positive volume, 173 a folded corner, and the top keeps a
    5.02 mm dent (`voxcol run` of the same scene: 117 cells and 5.00 mm; one thread: 119
    and 5.03 mm). At nu = 0.45 no cell folds in any frame and the dent recovers to
    0.015 mm. (The full 100 mm slab: 132 cells and 4.9 mm with springs alone, none at
    0.45.) Folding is a snap-through, so the counts move with the rounding (by 5 of 117
    here): the bands hold several times that.
    """
    folded, inverted, dent = deep_press(0.25, device)
    assert 95 <= inverted <= 140
    assert 150 <= folded[-1] <= 200
    assert dent == pytest.approx(5.0e-3, abs=0.3e-3)
    folded, inverted, dent = deep_press(0.45, device)
    assert max(folded) == 0 and inverted == 0
    assert dent < 0.1e-3  # measured 0.015 mm: the press is undone
