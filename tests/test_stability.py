"""The explicit stability check: refuses what blows up, accepts what does not."""

import numpy as np
import pytest

from voxcol import Material
from voxcol.simulator import Simulator, stable_dt


def kinetic_energy(body):
    v = body.velocities.numpy().astype(np.float64)
    return 0.5 * float((body.masses_np[:, None] * v * v).sum())


def shaken_block(block, device, material=None):
    body = block((4, 3, 3), 0.005, material or Material(youngs_modulus=5e4, viscosity=2.0), device=device,
                 fixed=np.arange(4))
    rng = np.random.default_rng(3)
    body.velocities.assign((rng.normal(size=(body.num_vertices, 3)) * 0.05).astype(np.float32))
    return body


def test_refuses_a_dt_above_the_limit_and_names_the_largest_stable_dt(block, device):
    body = shaken_block(block, device)
    limit = Simulator([body], dt=1e-9).stability_limit()
    with pytest.raises(ValueError, match=r"dt <= " + f"{limit.dt_max:.4g}".replace(".", r"\.")):
        Simulator([body], dt=1.01 * limit.dt_max)
    Simulator([body], dt=0.99 * limit.dt_max)


def test_the_bound_is_conservative_and_not_vacuous(block, device):
    """Below the bound the lattice stays bounded; well above it, it blows up."""
    body = shaken_block(block, device)
    limit = Simulator([body], dt=1e-9).stability_limit()
    sim = Simulator([body], dt=0.99 * limit.dt_max, gravity=(0, 0, 0))
    e0 = kinetic_energy(body)
    sim.step(3000)
    assert np.all(np.isfinite(body.positions.numpy()))
    assert kinetic_energy(body) < e0  # spring damping only removes energy

    body = shaken_block(block, device)
    sim = Simulator([body], dt=3.0 * limit.dt_max, gravity=(0, 0, 0), check_stability=False)
    sim.step(3000)
    x = body.positions.numpy()
    assert not np.all(np.isfinite(x)) or np.abs(x).max() > 1.0


def test_nonlinear_laws_tighten_the_bound_by_their_tangent_at_the_strain_limit(block, device):
    soft = Simulator([block((2, 2, 2), 0.01, Material(law="linear"), device=device)], dt=1e-9).stability_limit()
    stiff = Simulator([block((2, 2, 2), 0.01, Material(law="exponential", exponential_rate=4.0, strain_limit=0.5),
                             device=device)], dt=1e-9).stability_limit()
    assert stiff.omega_squared == pytest.approx(soft.omega_squared * np.exp(2.0), rel=1e-5)


def test_stable_dt_formula():
    assert stable_dt(4.0, 0.0) == pytest.approx(1.0)  # 2/omega
    # With damping the root of w^2 dt^2 + 2 b dt = 4.
    w2, b = 9.0, 1.5
    dt = stable_dt(w2, b)
    assert w2 * dt * dt + 2 * b * dt == pytest.approx(4.0)


def _stiff_fill(device, bulk_modulus=5.0e7):
    """A 2 cm shell expander filled by a stiff fluid (the reported case: K = 5e7 Pa)."""
    from voxcol import lattice
    from voxcol.drivers import FillSchedule, InflationDriver

    shell = lattice.ellipsoid((0.02, 0.02, 0.012), 0.004, Material(youngs_modulus=2e5, density=1100.0,
                                                                   viscosity=5.0),
                              shell_layers=1, device=device)
    v0 = shell.surface_volume()  # outer; the cavity is smaller, so a target of 1.05 x cavity pushes
    cavity = lattice.cavity_triangles(shell)
    from voxcol.body import signed_volume

    vc = signed_volume(shell.rest_positions.numpy(), cavity)
    assert 0 < vc < v0
    fill = InflationDriver(shell, cavity, FillSchedule([0.0], [1.05 * vc]), bulk_modulus=bulk_modulus)
    return shell, fill


def test_the_fill_pressure_is_in_the_explicit_bound(device):
    """A stiff fill's collective mode omega^2 = (K / V_t) sum |g|^2 / m sets the limit:
    0.9 x the bound without it was accepted and went NaN (reported); it is refused
    now, with the largest stable dt named, and 0.9 x the new bound stays finite."""
    shell, fill = _stiff_fill(device)
    springs_only = Simulator([shell], dt=1e-9, gravity=(0, 0, 0)).stability_limit().dt_max
    with_fill = Simulator([shell], [], [fill], dt=1e-9, gravity=(0, 0, 0)).stability_limit().dt_max
    assert with_fill < 0.5 * springs_only  # K = 5e7 dominates the springs' bound
    with pytest.raises(ValueError, match=r"dt <= " + f"{with_fill:.4g}".replace(".", r"\.")):
        Simulator([shell], [], [fill], dt=0.9 * springs_only, gravity=(0, 0, 0))
    # Positive control: the dt the old bound allowed blows the fill up ...
    sim = Simulator([shell], [], [fill], dt=0.9 * springs_only, gravity=(0, 0, 0), check_stability=False)
    sim.step(2000)
    x = shell.positions.numpy()
    assert not np.all(np.isfinite(x)) or np.abs(x).max() > 1.0
    sim.close()
    # ... and 0.9 x the new bound does not.
    shell, fill = _stiff_fill(device)
    sim = Simulator([shell], [], [fill], dt=0.9 * with_fill, gravity=(0, 0, 0))
    sim.step(2000)
    x = shell.positions.numpy().astype(np.float64)
    assert np.all(np.isfinite(x)) and np.abs(x - shell.rest_positions.numpy()).max() < 0.01
