"""The force-term interface: every term's energy is the potential of its force.

Each term of a small world (springs of two laws, cell volume terms, a line-rule
collision, a plane wall and a fill pressure) is checked through the interface a
solver uses: ``term.add_forces()`` against a central difference of ``term.energy()``
along a random direction, at rest (no damping force) and with the contact set held
fixed by a step far below the lattice spacing.
"""

import numpy as np
import pytest
import warp as wp

from voxcol import Collision, Material, lattice
from voxcol.drivers import FillSchedule, InflationDriver, PlaneWall
from voxcol.simulator import Simulator
from voxcol.terms import ForceTerm, JacobianKind

H = 0.004


def _world(device):
    soft = Material(youngs_modulus=3e3, poisson_ratio=0.45, law="cubic", cubic_coefficient=20.0)
    slab = lattice.slab((0.03, 0.03, 0.012), H, [(0.012, soft)], name="slab", device=device)
    shell = lattice.ellipsoid((0.01, 0.01, 0.006), H, Material(youngs_modulus=2e4), shell_layers=1,
                              center=(0.0, 0.0, 0.0065), name="shell", device=device)
    rng = np.random.default_rng(7)
    for body, scale in ((slab, 0.08), (shell, 0.05)):
        x = body.rest_positions.numpy().astype(np.float64)
        body.positions.assign((x + rng.normal(scale=scale * H, size=x.shape)).astype(np.float32))
    cavity = lattice.cavity_triangles(shell)
    from voxcol.body import signed_volume

    fill = InflationDriver(shell, cavity, FillSchedule([0.0], [1.2 * signed_volume(shell.rest_positions.numpy(),
                                                                                    cavity)]),
                           bulk_modulus=2e5)
    col = Collision(shell, slab, 0.0045, stiffness=40.0, eliminator="line")
    wall = PlaneWall(slab, (0.0, 0.0, -0.0115), (0.0, 0.0, 1.0), stiffness=30.0)  # the bottom rows are behind it
    sim = Simulator([slab, shell], [col], [fill], [wall], dt=1e-6, gravity=(0, 0, 0), check_stability=False)
    return sim


def _force(sim, term) -> np.ndarray:
    sim.model.forces.zero_()
    term.add_forces(measure=False)
    return sim.model.forces.numpy().astype(np.float64)


def test_the_step_is_the_list_of_its_terms(device):
    sim = _world(device)
    kinds = [type(t).__name__ for t in sim.terms]
    assert kinds == ["SpringTerm", "Collision", "CellVolumeTerm", "PlaneWall", "InflationDriver"]
    assert all(isinstance(t, ForceTerm) for t in sim.terms)
    assert [t.jacobian_kind for t in sim.terms] == [JacobianKind.ELEMENT, JacobianKind.SLOTS, JacobianKind.ELEMENT,
                                                   JacobianKind.SLOTS, JacobianKind.RANK_ONE]
    with pytest.raises(TypeError, match="observers"):
        Simulator(sim.bodies, force_terms=[object()], dt=1e-6)


@pytest.mark.parametrize("which", ["SpringTerm", "Collision", "CellVolumeTerm", "PlaneWall", "InflationDriver"])
def test_every_terms_force_is_minus_the_gradient_of_its_energy(which, device):
    sim = _world(device)
    term = next(t for t in sim.terms if type(t).__name__ == which)
    x0 = sim.model.positions.numpy().astype(np.float64)
    f = _force(sim, term)
    assert np.abs(f).max() > 0.0  # the configuration loads every term (positive control for the comparison)
    rng = np.random.default_rng(3)
    p = rng.normal(size=x0.shape)
    p /= np.abs(p).max()
    eps = 2e-6  # [m]: float32 positions near 1e-2 m round to ~1e-9 m; no contact switches over +-eps
    energies = []
    for s in (eps, -eps):
        sim.model.positions.assign((x0 + s * p).astype(np.float32))
        energies.append(term.energy())
    sim.model.positions.assign(x0.astype(np.float32))
    slope = (energies[0] - energies[1]) / (2 * eps)
    # Measured |slope + f.p| / |f.p|: springs 3.2e-4, collision 6.9e-4, walls 3.8e-4,
    # cells 1.3e-3, fill 1.5e-3 (energies from float32 positions, rounded ~1e-9 m, over a
    # 4e-6 m difference: ~2e-4, times the energy's curvature); 3e-3 is twice the worst.
    assert slope == pytest.approx(-float(np.sum(f * p)), rel=3e-3, abs=1e-3 * np.abs(f).sum() * eps)


def test_the_simulators_energy_is_invariant_but_for_gravity_under_a_translation(device):
    """Moving every body rigidly by dz leaves every term's energy unchanged (springs,
    cells, the contact between them and the fill depend on relative positions only)
    and raises gravity's by M g dz: an independent check of Simulator.energy()."""
    sim = _world(device)
    sim.terms = [t for t in sim.terms if type(t).__name__ != "PlaneWall"]  # a wall is not translation invariant
    sim.gravity = (0.0, 0.0, -9.81)
    x = sim.model.positions.numpy().astype(np.float64)
    e0 = sim.energy()
    dz = 1e-3  # [m]
    sim.model.positions.assign((x + [0.0, 0.0, dz]).astype(np.float32))
    e1 = sim.energy()
    mass = float(sim.model.masses.numpy().astype(np.float64).sum())
    # Measured |e1 - e0 - M g dz| / (M g dz) = 1.0e-5 (float32 positions near 1e-2 m,
    # rounded ~1e-9 m, in the elastic energies); 2e-4 leaves a factor 20.
    assert e1 - e0 == pytest.approx(mass * 9.81 * dz, rel=2e-4)


def test_a_refused_simulator_leaves_its_bodies_free(block, device):
    """A simulator refused after joining its bodies into a model detaches them, so the
    same bodies serve the next try, in any order (review finding)."""
    from voxcol.implicit import ImplicitSimulator

    a = block((2, 2, 2), 0.01, device=device, name="a")
    b = block((2, 2, 2), 0.01, device=device, name="b", origin=(0.0, 0.0, 0.05))
    with pytest.raises(ValueError, match="stability limit"):
        Simulator([a, b], dt=1.0)
    assert a.model is None and b.model is None
    with pytest.raises(ValueError, match="tolerance"):
        ImplicitSimulator([a, b], dt=1e-3, tolerance=-1.0)
    assert a.model is None
    sim = ImplicitSimulator([b, a], dt=1e-3)
    again = Simulator([a, b], dt=1e-6)  # the same set in another order shares the model
    assert again.model is sim.model and {x.name for x in again.bodies} == {"a", "b"}


def test_a_probe_made_before_the_simulator_follows_the_bodies(device):
    """A PenetrationProbe built before its bodies join a simulator (their arrays become
    views then) measures the live positions, not the arrays it was built on."""
    from voxcol.metrics import PenetrationProbe

    soft = Material(youngs_modulus=3e3)
    slab = lattice.slab((0.03, 0.03, 0.012), H, [(0.012, soft)], name="slab", device=device)
    cube = lattice.slab((0.008, 0.008, 0.008), H, [(0.008, soft)], center=(0.0, 0.0, 0.006), name="cube",
                        device=device)
    probe = PenetrationProbe(slab, cube)  # before the simulator
    sim = Simulator([slab, cube], dt=1e-6, gravity=(0, 0, 0), check_stability=False)
    x = cube.positions.numpy().astype(np.float64)
    x[:, 2] -= 0.001  # the cube's bottom (at z = -2 mm: a slab's centre is its top face) now 3 mm in
    sim.model.positions.assign(np.concatenate([slab.positions.numpy(), x.astype(np.float32)]))
    depths, _ = probe.probe()
    # The cube's bottom face is 3 mm below the slab's top (z = 0), 9 mm above its
    # bottom: 3 mm deep (a probe left on the pre-simulator arrays reads 0).
    assert depths.max() == pytest.approx(0.003, abs=1e-6)
