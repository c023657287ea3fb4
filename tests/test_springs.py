"""Spring laws against finite differences of their own energy and slope, and the
force kernel's symmetry and damping."""

import numpy as np
import pytest
import warp as wp

from voxcol import Body, Material
from voxcol.kernels import springs as sk
from voxcol.kernels.types import SpringLaw
from voxcol.materials import LAWS as LAW_NAMES

K = 120.0  # [N/m]
L0 = 0.004  # [m]
LAWS = {
    "linear": Material(law="linear"),
    "cubic": Material(law="cubic", cubic_coefficient=8.0),
    "exponential": Material(law="exponential", exponential_rate=6.0),
    "bilinear": Material(law="bilinear", knee_strain=0.08, knee_stiffness_ratio=4.0),
}
# Strains away from the bilinear knee and the exponential's switch at 0, where the
# slope has a kink and a central difference straddles it.
STRAINS = np.array([-0.35, -0.2, -0.05, 0.03, 0.15, 0.3, 0.45])


def evaluate(material, lengths, device):
    n = len(lengths)
    out = [wp.zeros(n, dtype=float, device=device) for _ in range(3)]
    wp.launch(sk.evaluate_spring_law, dim=n,
              inputs=[material.law_id, wp.vec2(*material.law_params), K, L0,
                      wp.array(lengths, dtype=float, device=device)],
              outputs=out, device=device)
    return [a.numpy().astype(np.float64) for a in out]


def test_law_keys_and_ids():
    # The ids are stored in device arrays and saved scenes name the keys: both stay put.
    assert LAW_NAMES == ("linear", "cubic", "exponential", "bilinear")
    assert [Material(law=name).law_id for name in LAW_NAMES] == [SpringLaw.LINEAR, SpringLaw.CUBIC,
                                                                 SpringLaw.EXPONENTIAL, SpringLaw.BILINEAR]
    assert [int(law) for law in SpringLaw] == [0, 1, 2, 3]


@pytest.mark.parametrize("law", LAWS)
def test_tension_is_energy_derivative_and_tangent_is_tension_derivative(law, device):
    mat = LAWS[law]
    lengths = L0 * (1.0 + STRAINS)
    h = 2e-3 * L0
    t, kt, _ = evaluate(mat, lengths, device)
    _, _, u_plus = evaluate(mat, lengths + h, device)
    _, _, u_minus = evaluate(mat, lengths - h, device)
    t_plus, _, _ = evaluate(mat, lengths + h, device)
    t_minus, _, _ = evaluate(mat, lengths - h, device)
    np.testing.assert_allclose((u_plus - u_minus) / (2 * h), t, rtol=2e-3, atol=1e-4 * K * L0)
    np.testing.assert_allclose((t_plus - t_minus) / (2 * h), kt, rtol=2e-3, atol=1e-3 * K)


@pytest.mark.parametrize("law", LAWS)
def test_zero_at_rest_and_small_strain_stiffness_is_k(law, device):
    t, kt, u = evaluate(LAWS[law], np.array([L0]), device)
    assert t[0] == 0.0 and u[0] == 0.0
    assert kt[0] == pytest.approx(K, rel=1e-6)


def test_laws_against_closed_forms(device):
    eps = np.array([-0.2, 0.1, 0.3])
    lengths = L0 * (1 + eps)
    expected = {
        "linear": eps,
        "cubic": eps + 8.0 * eps**3,
        "exponential": np.where(eps >= 0, (np.exp(6.0 * eps) - 1) / 6.0, eps),
        "bilinear": np.sign(eps) * np.where(np.abs(eps) <= 0.08, np.abs(eps), 0.08 + 4.0 * (np.abs(eps) - 0.08)),
    }
    for law, g in expected.items():
        t, _, _ = evaluate(LAWS[law], lengths, device)
        np.testing.assert_allclose(t, K * L0 * g, rtol=1e-5, err_msg=law)


def two_vertex_body(material_law, x, v, damping, device):
    mat = LAWS[material_law]
    rest = 0.01
    return Body(x, [0.1, 0.2], [[0, 1]], [rest], [K], [damping], np.zeros((0, 3), int),
                laws=[mat.law_id], law_params=[mat.law_params], velocities=v, device=device)


@pytest.mark.parametrize("law", LAWS)
def test_force_kernel_equal_opposite_and_along_spring(law, device):
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=(2, 3)) * 0.01
        body = two_vertex_body(law, x, None, 0.0, device)
        wp.launch(sk.accumulate_spring_forces, dim=1, inputs=[body.springs, body.positions, body.velocities],
                  outputs=[body.forces], device=device)
        f = body.forces.numpy().astype(np.float64)
        np.testing.assert_allclose(f[0], -f[1], atol=1e-6 * np.abs(f).max())
        d = x[1] - x[0]
        length = np.linalg.norm(d)
        # Tension of the same law through the scalar kernel, with this body's rest length.
        out = [wp.zeros(1, dtype=float, device=device) for _ in range(3)]
        wp.launch(sk.evaluate_spring_law, dim=1, inputs=[LAWS[law].law_id, wp.vec2(*LAWS[law].law_params), K, 0.01,
                  wp.array([length], dtype=float, device=device)], outputs=out, device=device)
        np.testing.assert_allclose(f[0], out[0].numpy()[0] * d / length, rtol=1e-4, atol=1e-7)


def test_damping_opposes_relative_velocity_and_dissipates(device):
    rng = np.random.default_rng(2)
    c = 0.7
    for _ in range(5):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        x = np.array([np.zeros(3), 0.01 * n])  # at rest length: elastic force zero
        v = rng.normal(size=(2, 3))
        body = two_vertex_body("linear", x, v, c, device)
        wp.launch(sk.accumulate_spring_forces, dim=1, inputs=[body.springs, body.positions, body.velocities],
                  outputs=[body.forces], device=device)
        f = body.forces.numpy().astype(np.float64)
        rate = np.dot(v[1] - v[0], n)
        np.testing.assert_allclose(f[0], c * rate * n, rtol=1e-4, atol=1e-7)
        power = np.dot(f[0], v[0]) + np.dot(f[1], v[1])
        assert power <= 0.0
        assert power == pytest.approx(-c * rate * rate, rel=1e-4, abs=1e-9)
