"""The E -> spring rule, checked by stretching a block of the lattice."""

import numpy as np
import pytest

from voxcol import Material
from voxcol.simulator import Simulator

E, RHO, H = 1.0e4, 1000.0, 0.01  # [Pa], [kg/m^3], [m]
CELLS = (12, 4, 4)  # long in x so the middle is free of the end effects (St Venant)


def stretched_block(block, neighbourhood, stress, device):
    """Pull the end faces with a uniform traction ``stress`` [Pa]; relax to equilibrium."""
    body = block(CELLS, H, Material(youngs_modulus=E, density=RHO), device=device, neighbourhood=neighbourhood)
    x = body.rest_positions.numpy().astype(np.float64)
    lx = CELLS[0] * H
    # Consistent nodal loads of a uniform traction on a face of bilinear quads:
    # weight 1 inside, 1/2 on the face's edges, 1/4 at its corners.
    ny, nz = CELLS[1], CELLS[2]
    weight = np.where(np.isclose(x[:, 1], 0) | np.isclose(x[:, 1], ny * H), 0.5, 1.0) * \
        np.where(np.isclose(x[:, 2], 0) | np.isclose(x[:, 2], nz * H), 0.5, 1.0)
    f = np.zeros_like(x)
    right, left = np.isclose(x[:, 0], lx), np.isclose(x[:, 0], 0.0)
    f[right, 0] = stress * H * H * weight[right]
    f[left, 0] = -stress * H * H * weight[left]
    body.external_forces.assign(f.astype(np.float32))
    limit = Simulator([body], dt=1.0, gravity=(0, 0, 0), check_stability=False).stability_limit()
    sim = Simulator([body], dt=0.9 * limit.dt_max, gravity=(0, 0, 0), damping=150.0)
    sim.step(int(0.6 / sim.dt))
    return body, x


def measured_strains(body, x):
    """Axial and lateral strain between interior planes, away from the loaded ends."""
    u = body.positions.numpy().astype(np.float64) - x
    a, b = 3 * H, (CELLS[0] - 3) * H
    ia, ib = np.isclose(x[:, 0], a), np.isclose(x[:, 0], b)
    axial = (u[ib, 0].mean() - u[ia, 0].mean()) / (b - a)
    mid = np.isclose(x[:, 0], CELLS[0] // 2 * H)
    wy = CELLS[1] * H
    lo, hi = mid & np.isclose(x[:, 1], 0.0), mid & np.isclose(x[:, 1], wy)
    lateral = (u[hi, 1].mean() - u[lo, 1].mean()) / wy
    return axial, lateral


# Per-cell spring coefficients c (k = c*E*h per cell), typed in once from the
# derivation in the README (and voxcol/materials.py): k_edge = 11/70, k_face = 3/35,
# k_body = 6/35 for the 26-neighbourhood; 1/10 and 1/5 for the 18-neighbourhood.
PUBLISHED_CELL_COEFFICIENTS = {26: (11 / 70, 3 / 35, 6 / 35), 18: (1 / 10, 1 / 5, 0.0)}
CELLS_PER_LINK = (4, 2, 1)  # an interior edge is shared by 4 cells, a face diagonal by 2


def lattice_elastic_constants(coefficients, e=1.0, h=1.0):
    """(C11, C12, C44) [Pa] of the infinite cubic central-spring lattice, by summing
    k |b|^2 n_i n_j n_k n_l / (2 V) over all 26 (or 18) neighbour vectors b of a vertex
    (numpy, independent of voxcol)."""
    c = np.zeros((3, 3, 3, 3))
    for b in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T:
        cls = int(np.abs(b).sum())
        if cls == 0:
            continue
        k = coefficients[cls - 1] * CELLS_PER_LINK[cls - 1] * e * h  # c*E*h_eq, h_eq = |b|/sqrt(cls) = h
        length = h * np.sqrt(cls)
        n = b / np.linalg.norm(b)
        c += 0.5 * k * length**2 * np.einsum("i,j,k,l->ijkl", n, n, n, n) / h**3
    return c[0, 0, 0, 0], c[0, 0, 1, 1], c[0, 1, 0, 1]


@pytest.mark.parametrize("neighbourhood", [26, 18])
def test_published_coefficients_make_the_infinite_lattice_isotropic_with_the_input_modulus(neighbourhood):
    c11, c12, c44 = lattice_elastic_constants(PUBLISHED_CELL_COEFFICIENTS[neighbourhood], e=E, h=H)
    assert c11 - c12 == pytest.approx(2.0 * c44, rel=1e-12)  # isotropy
    assert c12 == pytest.approx(c44, rel=1e-12)  # the Cauchy relation of central springs
    e_lattice = (c11 - c12) * (c11 + 2 * c12) / (c11 + c12)
    assert e_lattice == pytest.approx(E, rel=1e-12)
    assert c12 / (c11 + c12) == pytest.approx(0.25, rel=1e-12)  # the Poisson ratio it pins


# The stretch test's measured values (this 2-core CPU, 2 threads; one thread differs by
# at most 4e-5, a fixed thread count repeats bit for bit). What is left from exactly
# E and 1/4 comes from the finite 12x4x4 block (end and side effects), not the rule.
# The tolerances leave 5e-4 on E_eff/E and on nu around them: over 10x the thread-count
# spread, room for another device's float32 rounding of a 1e-3 strain, and far below
# any error in the rule (a wrong coefficient moves E_eff by percent).
STRETCH = {26: (1.00050, 0.25008), 18: (1.00079, 0.25000)}


@pytest.mark.parametrize("neighbourhood", [26, 18])
def test_stretch_gives_the_input_youngs_modulus_and_a_quarter_poisson_ratio(block, neighbourhood, device):
    stress = 1e-3 * E  # 0.1 % strain: the small-strain modulus
    body, x = stretched_block(block, neighbourhood, stress, device)
    axial, lateral = measured_strains(body, x)
    e_eff = stress / axial
    nu_eff = -lateral / axial
    print(f"neighbourhood {neighbourhood}: E_eff/E = {e_eff / E:.6f}, nu = {nu_eff:.6f}")
    e_measured, nu_measured = STRETCH[neighbourhood]
    assert e_eff / E == pytest.approx(e_measured, abs=5e-4)  # README: 1.0005 (26), 1.0008 (18)
    assert nu_eff == pytest.approx(nu_measured, abs=5e-4)  # README: 0.250; the Cauchy value 1/4
    assert nu_eff == pytest.approx(0.25, abs=1e-3)


def test_mass_is_density_times_volume(block, device):
    body = block((3, 4, 5), H, Material(density=RHO), device=device)
    assert body.total_mass == pytest.approx(RHO * 60 * H**3, rel=1e-9)
    x = body.rest_positions.numpy()
    corner = np.flatnonzero(np.all(np.isclose(x, 0.0), axis=1))
    interior = np.flatnonzero(np.all((x > 0.5 * H) & (x < np.array([2.5, 3.5, 4.5]) * H), axis=1))
    assert body.masses_np[corner[0]] == pytest.approx(RHO * H**3 / 8)
    np.testing.assert_allclose(body.masses_np[interior], RHO * H**3)


@pytest.mark.parametrize("field,value", [
    ("youngs_modulus", 0.0), ("youngs_modulus", -5.0), ("density", float("nan")),
    ("viscosity", -1.0), ("strain_limit", 1.5), ("exponential_rate", float("inf")),
])
def test_material_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        Material(**{field: value})


def test_material_rejects_unknown_law():
    with pytest.raises(ValueError, match="law must be one of"):
        Material(law="hyperelastic")


VOLUME_STRETCH = {0.35: (1.00021, 0.34999), 0.45: (0.99987, 0.44976)}


@pytest.mark.parametrize("nu", [0.35, 0.45])
def test_volume_term_raises_the_poisson_ratio_and_keeps_youngs_modulus(block, device, nu):
    stress = 1e-3 * E
    body = block(CELLS, H, Material(youngs_modulus=E, density=RHO, poisson_ratio=nu), device=device)
    assert body.num_volume_cells == CELLS[0] * CELLS[1] * CELLS[2]
    x = body.rest_positions.numpy().astype(np.float64)
    weight = np.where(np.isclose(x[:, 1], 0) | np.isclose(x[:, 1], CELLS[1] * H), 0.5, 1.0) * \
        np.where(np.isclose(x[:, 2], 0) | np.isclose(x[:, 2], CELLS[2] * H), 0.5, 1.0)
    f = np.zeros_like(x)
    right, left = np.isclose(x[:, 0], CELLS[0] * H), np.isclose(x[:, 0], 0.0)
    f[right, 0] = stress * H * H * weight[right]
    f[left, 0] = -stress * H * H * weight[left]
    body.external_forces.assign(f.astype(np.float32))
    limit = Simulator([body], dt=1.0, gravity=(0, 0, 0), check_stability=False).stability_limit()
    sim = Simulator([body], dt=0.9 * limit.dt_max, gravity=(0, 0, 0), damping=150.0)
    sim.step(int(0.8 / sim.dt))
    axial, lateral = measured_strains(body, x)
    print(f"nu {nu}: E_eff/E = {stress / axial / E:.6f}, nu_eff = {-lateral / axial:.6f}")
    # Measured (2 threads; one thread within 4e-5): E_eff/E = 1.00021 and nu = 0.34999 at 0.35; 0.99987
    # and 0.44976 at 0.45 (README: "nu = 0.3500 and 0.4498, E_eff/E = 1.000"). Tolerances as
    # in the stretch test above: 5e-4 around each, above float32 rounding, below any rule error.
    e_measured, nu_measured = VOLUME_STRETCH[nu]
    assert stress / axial / E == pytest.approx(e_measured, abs=5e-4)
    assert -lateral / axial == pytest.approx(nu_measured, abs=5e-4)


def test_volume_modulus_rule():
    assert Material(poisson_ratio=0.25).volume_modulus == 0.0
    m = Material(youngs_modulus=1e4, poisson_ratio=0.45)
    mu = 1e4 / (2 * 1.45)
    assert m.spring_youngs_modulus * 0.4 == pytest.approx(mu)
    assert m.volume_modulus + m.spring_youngs_modulus / 1.5 == pytest.approx(1e4 / (3 * (1 - 0.9)))
    with pytest.raises(ValueError, match="poisson_ratio"):
        Material(poisson_ratio=0.2)
