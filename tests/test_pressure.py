"""Fill pressure, enclosed volume and the rigid wall, against closed forms."""

import numpy as np
import pytest
import warp as wp

from voxcol import Material, lattice
from voxcol.body import signed_volume
from voxcol.drivers import FillSchedule, InflationDriver, PlaneWall
from voxcol.simulator import Simulator


def shell(device, axes=(0.04, 0.04, 0.02)):
    return lattice.ellipsoid(axes, 0.005, Material(youngs_modulus=2e5, density=1100.0, viscosity=0.5),
                             shell_layers=1, shell_thickness=0.004, device=device, name="expander")


def test_enclosed_volume_and_pressure_forces(device):
    body = shell(device)
    tris = lattice.cavity_triangles(body)
    target = 1.3 * lattice.cavity_volume(body)
    drv = InflationDriver(body, tris, FillSchedule([0.0], [target]), bulk_modulus=1e4)
    body.forces.zero_()
    drv.add_forces()
    v = signed_volume(body.positions.numpy(), tris)
    assert drv.volume == pytest.approx(v, rel=1e-5)
    p = 1e4 * (target - v) / target
    assert drv.pressure == pytest.approx(p, rel=1e-4)
    f = body.forces.numpy().astype(np.float64)
    # A uniform pressure on a closed surface has zero resultant ...
    assert np.abs(f.sum(axis=0)).max() < 1e-5 * np.abs(f).sum()
    # ... and its virtual work is p * dV: f . n summed equals p * dV/dx . n (finite difference).
    x = body.positions.numpy().astype(np.float64)
    direction = np.random.default_rng(0).normal(size=x.shape)
    eps = 1e-6
    dv = (signed_volume(x + eps * direction, tris) - signed_volume(x - eps * direction, tris)) / (2 * eps)
    assert (f * direction).sum() == pytest.approx(p * dv, rel=1e-3)


def test_overfull_cavity_has_no_suction(device):
    body = shell(device)
    tris = lattice.cavity_triangles(body)
    drv = InflationDriver(body, tris, FillSchedule([0.0], [0.5 * lattice.cavity_volume(body)]), bulk_modulus=1e4)
    body.forces.zero_()
    drv.add_forces()
    assert drv.pressure == 0.0
    assert not np.any(body.forces.numpy())


@pytest.mark.slow
def test_inflation_tracks_its_schedule(device):
    """README: "the volume tracks the schedule to within p/K" (22 500 explicit substeps,
    about 7 s of CPU)."""
    body = shell(device)
    v0 = lattice.cavity_volume(body)
    sched = FillSchedule([0.0, 0.3], [v0, 1.5 * v0])
    k = 5e5
    drv = InflationDriver(body, lattice.cavity_triangles(body), sched, bulk_modulus=k)
    sim = Simulator([body], drivers=[drv], dt=2e-5, gravity=(0, 0, 0), damping=20.0)
    for _ in range(9):
        sim.step(2500)
        shortfall = lattice.cavity_volume(body) / sched.volume(sim.time) - 1.0
        # Measured: the shortfall equals -p/K to 1e-5 at every sample (p read a substep
        # earlier); 5e-5 leaves room for that lag and float32 volumes.
        assert shortfall == pytest.approx(-drv.pressure / k, abs=5e-5), sim.time
    # Measured 0.868 % short at the end (the pressure that holds the stretched wall).
    assert lattice.cavity_volume(body) == pytest.approx(1.5 * v0, rel=0.01)


def test_plane_wall_pushes_only_vertices_behind_it(block, device):
    body = block((2, 2, 1), 0.01, Material(), device=device, origin=(0.0, 0.0, -0.002))
    wall = PlaneWall(body, (0, 0, 0), (0, 0, 2.0), stiffness=300.0)
    body.forces.zero_()
    wall.add_forces()
    x = body.positions.numpy()
    f = body.forces.numpy()
    behind = x[:, 2] < 0
    np.testing.assert_allclose(f[behind, 2], 300.0 * 0.002, rtol=1e-4)
    assert not np.any(f[~behind])
    assert not np.any(f[:, :2])
    assert wall.force.numpy()[0][2] == pytest.approx(300.0 * 0.002 * behind.sum(), rel=1e-4)
    # The metric is a mean over the calls since it was last read, not a running sum.
    wall.add_forces()
    wall.add_forces()
    np.testing.assert_allclose(wall.mean_force(), [0.0, 0.0, 300.0 * 0.002 * behind.sum()], rtol=1e-4)
    wall.add_forces()
    np.testing.assert_allclose(wall.mean_force(), [0.0, 0.0, 300.0 * 0.002 * behind.sum()], rtol=1e-4)


def test_schedule_and_wall_reject_bad_input(block, device):
    with pytest.raises(ValueError, match="volumes must be positive"):
        FillSchedule([0.0, 1.0], [1e-4, 0.0])
    with pytest.raises(ValueError, match="increase"):
        FillSchedule([1.0, 0.5], [1e-4, 2e-4])
    body = block((1, 1, 1), 0.01, Material(), device=device)
    with pytest.raises(ValueError, match="normal must not be zero"):
        PlaneWall(body, (0, 0, 0), (0, 0, 0), stiffness=1.0)
    with pytest.raises(ValueError, match="stiffness"):
        PlaneWall(body, (0, 0, 0), (0, 0, 1), stiffness=-1.0)
    with pytest.raises(ValueError, match="no cavity"):
        InflationDriver(body, np.zeros((0, 3), int), FillSchedule([0.0], [1e-4]), bulk_modulus=1.0)


def test_inflation_tracks_its_schedule_with_implicit_steps_far_above_the_pressure_limit(device):
    """The fill pressure is in the implicit system: with K = 2 MPa the cavity's
    collective mode alone limits an explicit pressure to dt of about 1e-4 s; here
    dt = 5 ms is stable and the cavity follows its schedule."""
    from voxcol.implicit import ImplicitSimulator

    body = shell(device)
    v0 = lattice.cavity_volume(body)
    sched = FillSchedule([0.0, 0.3], [v0, 1.5 * v0])
    drv = InflationDriver(body, lattice.cavity_triangles(body), sched, bulk_modulus=2e6)
    sim = ImplicitSimulator([body], drivers=[drv], dt=5e-3, gravity=(0, 0, 0), damping=20.0, max_iterations=500)
    volumes = []
    for _ in range(18):
        sim.step(5)
        volumes.append(lattice.cavity_volume(body))
    assert sim.total_failures == 0
    assert np.all(np.isfinite(body.positions_np()))
    # Measured: 0.22 % short at the end, and at most 0.81 % short of the schedule over
    # the fill (0.76 % at step 6): tolerances 0.3 % and 1 %.
    assert volumes[-1] == pytest.approx(1.5 * v0, rel=0.003)
    for i, v in enumerate(volumes):
        assert v == pytest.approx(sched.volume(sim.dt * 5 * (i + 1)), rel=0.01), i
