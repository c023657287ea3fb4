"""Validation against a published solution: a flat punch pressed into a bonded layer.

A homogeneous slab on a rigid base (bottom fixed) is pressed by a rigid flat-ended
cylindrical punch of radius a (every punch vertex driven), through the voxel
collision and the "line" penalty rule (or the "surface" rule, ``rule=``). Sneddon's half-space solution,

    F = 2 a E delta / (1 - nu^2),

is corrected for the layer of thickness H bonded to a rigid base by Hayes et al.'s
factor kappa(a/H, nu) (Hayes, Keer, Herrmann & Mockros 1972, "A mathematical
analysis for indentation tests of articular cartilage", J. Biomech. 5:541-551,
Table 1). E and nu are the lattice's own effective values: E as input (the stretch
test in tests/test_materials.py measures E_eff/E = 1.0005) and nu = 1/4 (the Cauchy
relation of a central-spring lattice).

kappa for a/H = 0.2: 1.207 at nu = 0.30 and 1.218 at nu = 0.35 (Hayes' table; its
nu = 0.5 column, 1.281, agrees with public implementations of the correction);
linear extrapolation gives 1.196 at nu = 0.25. At this a/H kappa changes by under
1 % over nu = 0.25-0.30, so the extrapolation is not what decides the comparison.

Through the surface rule the lattice reads high in proportion to the spacing (1.24,
1.14, 1.11 at 5, 3.3, 2.5 mm, the shallowest depth; README, "Validation"): the first
ring of slab vertices outside the rim is dragged to the punch's depth by the punch's
rim vertices pressing the slab triangles that straddle the rim, a contact about
0.43 h wider in radius. No factor is applied for it.

The depth delta is measured, not prescribed: the mean sinking of the slab's top
vertices under the punch (radius < 0.7 a), so the penalty shell's small overlap
does not enter. The force is the contact force on the punch averaged over the end
of each hold (``voxcol.metrics.ContactForceMeter``, as in the scene metrics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

A_OVER_H = 0.2
HAYES_KAPPA = {0.30: 1.207, 0.35: 1.218}  # flat punch, bonded layer, a/H = 0.2
NU = 0.25


def hayes_kappa(nu: float = NU) -> float:
    """kappa(a/H = 0.2, nu), linear in nu through Hayes' 0.30 and 0.35 entries."""
    (n0, k0), (n1, k1) = sorted(HAYES_KAPPA.items())
    return k0 + (nu - n0) * (k1 - k0) / (n1 - n0)


def sneddon_hayes_force(a: float, youngs_modulus: float, depth: float, nu: float = NU) -> float:
    """Reaction [N] of a rigid flat punch of radius a [m] pressed depth [m] into a
    bonded layer with a/H = 0.2 of modulus E [Pa] and Poisson ratio nu."""
    return 2.0 * a * youngs_modulus * depth / (1.0 - nu * nu) * hayes_kappa(nu)


@dataclass
class IndentationPoint:
    spacing: float  # lattice spacing [m]
    depth: float  # measured indentation [m]
    force: float  # measured reaction [N]
    reference: float  # Sneddon + Hayes [N]

    @property
    def ratio(self) -> float:
        return self.force / self.reference


RULES = ("line", "surface")
SURFACE_THICKNESS = 2.0e-4  # [m]: the surface rule's contact thickness at every spacing


def contact_setup(rule: str, spacing: float, youngs_modulus: float) -> dict:
    """The contact of the punch for ``rule``: the Collision's arguments and the distance
    [m] at which the punch's bottom face comes to rest over the slab (the standoff).

    Also the height [m] the punch starts at (``start``, 5 % of h beyond the standoff).
    line: r = h, k = 5 E h, standoff r (vertices repel within r). surface: the
    thickness 0.2 mm at every spacing, the punch's own vertices' half that (the
    bundled scenes' ``a_thickness``), standoff 0; the stiffness from the rule k >=
    2 F / delta (``voxcol.collision.surface``), F the load of one slab vertex, p h^2:
    at the deepest point (2 mm) the mean pressure is p = 0.16 E and the flat punch's rim
    carries about 3x the mean, so k = 4 (3 * 0.16 E h^2) / delta ~ 2 E h^2 / delta keeps
    every loaded vertex at least 0.29 delta off the punch (d = delta - sqrt(2 delta F / k)). r = h sizes the grid (it must
    exceed the band plus the slab triangles' reach, h / sqrt 2).
    """
    if rule == "line":
        return dict(radius=spacing, stiffness=5.0 * youngs_modulus * spacing, eliminator="line", standoff=spacing,
                    start=1.05 * spacing)
    if rule == "surface":
        k = 2.0 * youngs_modulus * spacing ** 2 / SURFACE_THICKNESS
        return dict(radius=spacing, stiffness=k, eliminator="surface", thickness=SURFACE_THICKNESS,
                    a_thickness=0.5 * SURFACE_THICKNESS, standoff=0.0, start=0.05 * spacing)
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


INTEGRATORS = ("explicit", "implicit", "quasi_static")


def default_integrator(rule: str) -> str:
    """The integrator ``indentation`` uses for ``rule`` unless told (see there)."""
    return "quasi_static" if rule == "surface" else "explicit"


IMPLICIT_DT = 2.0e-3  # [s]: 175 steps a hold; at 5 mm it gives the explicit run's force and depth to 4 digits
# [N]: the load steps' largest net force on a slab vertex, 5e-5 of the shallowest
# reaction; at 5 mm the rows agree with 1e-6 N's to 5 digits (3.3 mm ended at 3.6e-6 N
# at 2 mm deep, 100 Newton steps, with 1e-6 N)
EQUILIBRIUM_TOLERANCE = 1.0e-5
EQUILIBRIUM_MAX_STEPS = 100
MAX_REDOS = 8  # a load step recomputed with a doubled margin each time: 3 at 1.67 mm


def indentation(spacing: float, depths=(0.0005, 0.001, 0.002), *, radius: float = 0.01,
                youngs_modulus: float = 1.0e4, rule: str = "line", integrator: str | None = None,
                device=None) -> list[IndentationPoint]:
    """Press the punch to each depth [m] in turn, hold, and measure force and depth,
    through the contact ``rule`` ("line" or "surface", see ``contact_setup``).

    integrator: "explicit" (0.8 of the stability limit) or "implicit" (backward
    Euler, ``IMPLICIT_DT``, through the ramps and holds) or "quasi_static" (each depth
    a load step solved to equilibrium, ``QuasiStatic.solve_equilibrium``: net force at
    most ``EQUILIBRIUM_TOLERANCE``, the multigrid preconditioner; the state Sneddon's
    solution describes, with no ramp, hold or damping to wait out; a depth that does not
    settle raises RuntimeError). Default explicit for "line" (the README's table) and
    quasi_static for "surface", whose stiff thin band needs 3.2x the line rule's
    explicit substeps (measured at 5 mm, 1 mm deep: 0.3716 N implicit, 0.3717 N explicit,
    1.184 mm both; quasi-static 0.37161 N at 1.1845 mm, in 5 s for the three depths
    where the implicit run takes about 50 s a depth)."""
    if integrator is None:
        integrator = default_integrator(rule)
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    from .. import lattice
    from ..collision import Collision
    from ..drivers import KinematicDriver, TranslationPath
    from ..materials import Material
    from ..metrics import ContactForceMeter
    from ..simulator import Simulator

    thickness = radius / A_OVER_H
    width = 12.0 * radius
    tissue = Material("homogeneous", youngs_modulus=youngs_modulus, density=1000.0,
                      viscosity=2e-5 * youngs_modulus)
    slab = lattice.slab((width, width, thickness), spacing, tissue, fix_bottom=True, name="slab", device=device)
    # The punch is driven whole, so its lattice costs nothing but contact queries: a
    # finer one leaves no gap for a slab vertex to slip between its vertices.
    punch_spacing = 0.5 * spacing
    contact = contact_setup(rule, spacing, youngs_modulus)
    standoff, gap = contact.pop("standoff"), contact.pop("start")  # the punch starts 5 % of h beyond the standoff
    punch_height = 2.0 * spacing
    punch = lattice.cylinder(radius, punch_height, punch_spacing, Material("rigid", youngs_modulus=youngs_modulus),
                             center=(0.0, 0.0, gap + 0.5 * punch_height), name="punch", device=device)

    # Ramp 0.1 s to each depth, hold 0.25 s: a quasi-static load (the layer's lowest
    # mode has a period of about 4H/c = 0.06 s and is damped out within a hold).
    ramp, hold = 0.1, 0.25
    times, disp = [0.0], [[0.0, 0.0, 0.0]]
    t = 0.0
    for d in depths:
        t += ramp
        times.append(t)
        disp.append([0.0, 0.0, -(gap - standoff + d)])
        t += hold
        times.append(t)
        disp.append([0.0, 0.0, -(gap - standoff + d)])
    driver = KinematicDriver(punch, np.arange(punch.num_vertices), TranslationPath(times, disp), name="punch")
    col = Collision(punch, slab, contact.pop("radius"), damping=0.0, **contact)

    meter = ContactForceMeter(col)  # the force on the punch, averaged over substeps
    if integrator == "quasi_static":
        from ..implicit import ImplicitSimulator

        sim = ImplicitSimulator([slab, punch], [col], [driver], dt=IMPLICIT_DT, gravity=(0, 0, 0),
                                preconditioner="multigrid")
    elif integrator == "implicit":
        from ..implicit import ImplicitSimulator

        sim = ImplicitSimulator([slab, punch], [col], [driver], observers=[meter], dt=IMPLICIT_DT, gravity=(0, 0, 0),
                                damping=60.0)
    else:
        probe = Simulator([slab, punch], [col], [driver], dt=1.0, gravity=(0, 0, 0), check_stability=False)
        dt = 0.8 * probe.stability_limit().dt_max
        sim = Simulator([slab, punch], [col], [driver], observers=[meter], dt=dt, gravity=(0, 0, 0), damping=60.0)

    rest = slab.rest_positions.numpy().astype(np.float64)
    top = slab.vertex_sets["top"]
    under = top[np.hypot(rest[top, 0], rest[top, 1]) < 0.7 * radius]
    points = []
    for i, d in enumerate(depths):
        t_end = times[2 + 2 * i]
        if integrator == "quasi_static":
            result = _load_step(sim, col, t_end)
            if not result["converged"]:
                raise RuntimeError(f"indentation at spacing {spacing} m, depth {d} m: no equilibrium within "
                                   f"{EQUILIBRIUM_MAX_STEPS} Newton steps (net force {result['residual_N']:.2e} N)")
            sim.compute_forces()
            meter.mean()
            meter.sample()  # the contact force at the equilibrium state
            z = slab.positions.numpy()[under, 2].astype(np.float64)
            depth, force = float(np.mean(rest[under, 2] - z)), float(meter.mean()[2])
            points.append(IndentationPoint(spacing, depth, force, sneddon_hayes_force(radius, youngs_modulus, depth)))
            continue
        average_from = t_end - 0.1 * hold
        while sim.time < average_from:
            sim.substep()
        meter.mean()  # start averaging here
        sinks = []
        while sim.time < t_end:
            sim.substep()
            z = slab.positions.numpy()[under, 2].astype(np.float64)
            sinks.append(float(np.mean(rest[under, 2] - z)))
        depth, force = float(np.mean(sinks)), float(meter.mean()[2])  # the slab's push on the punch
        points.append(IndentationPoint(spacing, depth, force, sneddon_hayes_force(radius, youngs_modulus, depth)))
    return points


def _load_step(sim, col, time: float) -> dict:
    """``sim.solve_equilibrium`` at ``time`` [s], recomputed from its start while the
    collision adapted (``Collision.check_overflow``: the surface rule's margin grows
    when the punch's move passed it, as the runner does a frame): a load step that
    moves the punch 1 mm at once would otherwise start with slab vertices deeper
    inside the punch than the band finds (measured at 2.5 mm: 0.57 mm of sinking
    where 2.17 mm was right)."""
    start = [wp.clone(b.positions) for b in sim.bodies]
    clock = sim.time
    for _ in range(MAX_REDOS + 1):
        result = sim.solve_equilibrium(EQUILIBRIUM_TOLERANCE, EQUILIBRIUM_MAX_STEPS, time=time)
        if not col.check_overflow():
            return result
        for b, x in zip(sim.bodies, start):
            wp.copy(b.positions, x)
            b.velocities.zero_()
        sim.time = clock
        for d in sim.drivers:
            d.set_time(clock)
        col.restored()
    raise RuntimeError(f"load step to t = {time} s recomputed {MAX_REDOS} times and the contact still adapts")


def run(spacings=(0.005, 0.0033, 0.0025), out=print, device=None, rule: str = "line",
        integrator: str | None = None) -> list[IndentationPoint]:
    """Print the reaction against Sneddon + Hayes at three depths and three spacings."""
    integrator = integrator or default_integrator(rule)
    how = "load steps to equilibrium" if integrator == "quasi_static" else f"{integrator} steps"
    out(f"flat punch a = 10 mm on a bonded layer, a/H = {A_OVER_H}, E = 10 kPa, lattice nu = {NU}, "
        f"kappa = {hayes_kappa():.3f}, contact rule {rule!r}, {how}")
    out(f"{'spacing [mm]':>12} {'a/spacing':>9} {'depth [mm]':>10} {'force [N]':>10} {'reference [N]':>13} {'ratio':>7}")
    results = []
    for h in spacings:
        for p in indentation(h, device=device, rule=rule, integrator=integrator):
            results.append(p)
            out(f"{h * 1e3:12.2f} {0.01 / h:9.1f} {p.depth * 1e3:10.3f} {p.force:10.4f} {p.reference:13.4f} "
                f"{p.ratio:7.3f}")
    return results


if __name__ == "__main__":  # pragma: no cover
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    run()
