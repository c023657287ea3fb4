"""The load step's overshoot settle (``QuasiStatic._settle_overshoots``): a contact vertex
whose Newton step carried it over a crease of the other surface, where its force turns,
is bisected back along that step to where the force along it changes sign.

The case: a cube standing on a corner in a V groove (``tests/test_crease_blend.py``'s
groove), every vertex fixed but the corner, which is pressed into the groove's bottom
line. With the crease blend off the closest triangle alone acts, and the corner's force
across the groove jumps by f |n_a - n_b| at the bisector: the non-smooth field that holds
a Newton iterate on one flank and the next on the other."""

import numpy as np
import pytest

from voxcol import Body, Material
from voxcol.collision import Collision
from voxcol.implicit import ImplicitSimulator
from voxcol.implicit import newton as newton_module
from voxcol.implicit import quasi_static

H = 0.01  # [m]
SLOPE = 0.2  # the flanks rise 0.2 m/m
OVERSHOOT = 2.0e-5  # [m]: the corner's step over the groove, -20 um to +20 um across it


def _groove(device, hex_mesh, corner_down):
    v, c = hex_mesh((4, 4, 2), H)
    top = v[:, 2] > 2 * H - 1e-9
    v[top, 2] += SLOPE * np.abs(v[top, 0] - 2 * H)
    a = Body.from_hex_mesh(v, c, Material(youngs_modulus=3e3), spacing=H, fixed=np.ones(len(v), bool),
                           device=device, name="groove")
    vb, cb = hex_mesh((1, 1, 1), 0.7 * H)
    vb = vb @ corner_down.T
    # the corner 0.5 mm below the groove's bottom line: in contact with both flanks
    vb = vb - vb[np.argmin(vb[:, 2])] + np.array([2 * H, 1.5 * H, 2 * H - 5e-4])
    free = np.ones(len(vb), bool)
    free[np.argmin(vb[:, 2])] = False
    b = Body.from_hex_mesh(vb, cb, Material(youngs_modulus=3e3), spacing=0.7 * H, fixed=free, device=device,
                           name="corner", spatial_order=False)
    col = Collision(a, b, H, stiffness=200.0, eliminator="surface", thickness=0.1 * H)
    col.eliminator.law.crease_blend = 0  # the closest triangle alone: the force jumps at the bisector
    sim = ImplicitSimulator([a, b], [col], dt=1e-3, gravity=(0, 0, 0))
    corner = a.num_vertices + int(np.argmin(vb[:, 2]))
    return sim, corner


def _stepped(sim, corner, start_x, end_x):
    """The state after a Newton step that moved the corner from ``start_x`` to ``end_x``
    [m] across the groove: the line's start and its net force in the Newton buffers, as
    ``_solve_equilibrium`` leaves them, the iterate at the end."""
    nb = sim._newton_buffers()
    x = sim.model.positions.numpy().copy()
    x[corner, 0] = start_x
    sim.model.positions.assign(x)
    sim.newton_residual(1.0, 0.0, inertia=False)
    sim.save_iterate()
    nb["r_start"].assign(nb["r"].numpy())
    x[corner, 0] = end_x
    sim.model.positions.assign(x)
    res = sim.newton_residual(1.0, 0.0, inertia=False)
    phi, _ = sim.potential()
    return res, phi


def test_a_step_over_the_crease_is_bisected_back_to_where_the_force_turns(device, hex_mesh, corner_down):
    sim, corner = _groove(device, hex_mesh, corner_down)
    nb = sim._newton_buffers()
    bottom = 2 * H
    res, phi = _stepped(sim, corner, bottom - OVERSHOOT, bottom + OVERSHOOT)
    across = nb["r"].numpy()[corner, 0]
    assert across < 0.0 < nb["r_start"].numpy()[corner, 0]  # the force turned: pushed back towards the bottom
    kept, settled_res, settled_phi = sim._settle_overshoots(1.0, 1e-6, res, phi)
    x = sim.model.positions.numpy()[corner, 0]
    print(f"net force {res:.3e} -> {settled_res:.3e} N, potential {phi:.6e} -> {settled_phi:.6e} J, "
          f"corner {(x - bottom) * 1e6:+.4f} um off the bottom line")
    assert kept
    # Bisection over the 40 um step to 2^-6 of it (0.625 um: the last interval's width, twice
    # the midpoint's worst error; measured 0.30 um, t = 0.4922 against the turn's 0.4998 from a
    # 4001-point scan of the force along the move), plus float32's 1.9e-9 m at 20 mm:
    # the jump is on the bisector by the groove's symmetry (the corner's springs pull it
    # nowhere across: its rest position is on the line).
    assert abs(x - bottom) <= 2 * OVERSHOOT * 2.0 ** -quasi_static.OVERSHOOT_BISECTIONS + 4e-9
    assert settled_res < res
    # The potential is lower (the minimum along the step), not only within its noise.
    assert settled_phi < phi
    # A second settle from there finds no overshoot to undo: the step it would measure is
    # the one just made, and nothing moves.
    before = sim.model.positions.numpy().copy()
    sim.save_iterate()
    kept_again, _, _ = sim._settle_overshoots(1.0, 1e-6, settled_res, settled_phi)
    assert not kept_again
    np.testing.assert_array_equal(sim.model.positions.numpy(), before)


def test_a_step_that_stays_on_one_flank_is_left_as_it_is(device, hex_mesh, corner_down):
    """The control: a step towards the bottom line that stops short of it (the force
    still points along it) is no overshoot: no force evaluation moves anything, and the
    iterate is bit for bit the one the step reached."""
    sim, corner = _groove(device, hex_mesh, corner_down)
    bottom = 2 * H
    res, phi = _stepped(sim, corner, bottom - 3 * OVERSHOOT, bottom - OVERSHOOT)
    assert sim._nb["r"].numpy()[corner, 0] > 0.0
    before = sim.model.positions.numpy().copy()
    kept, out_res, out_phi = sim._settle_overshoots(1.0, 1e-6, res, phi)
    assert not kept and out_res == res and out_phi == phi
    np.testing.assert_array_equal(sim.model.positions.numpy(), before)


def _load_step(sim, corner, monkeypatch):
    x = sim.model.positions.numpy().copy()
    x[corner, 0] += 1e-3  # 1 mm up one flank
    sim.model.positions.assign(x)
    log = []
    original = sim._settle_overshoots

    def recording(h, tol, res, phi):
        out = original(h, tol, res, phi)
        log.append((res, phi, out))
        return out

    monkeypatch.setattr(sim, "_settle_overshoots", recording)
    return sim.solve_equilibrium(1e-7, 40), log


def test_a_load_step_settles_sooner_and_never_raises_the_energy(device, hex_mesh, corner_down, monkeypatch):
    """A whole load step (the corner pressed from 1 mm up one flank, the crease blend on
    as every load step has it): every settle kept lowered the net force and did not
    raise the potential beyond its rounding noise, and the step converged in fewer
    Newton iterations than without settles (measured 11 with one settle against 16,
    whose iterates 4-8 stayed at 7.7e-3-2.9e-3 N while the corner crossed the bottom)."""
    sim, corner = _groove(device, hex_mesh, corner_down)
    info, log = _load_step(sim, corner, monkeypatch)
    assert info["converged"] and info["settled_overshoots"] >= 1
    assert info["settled_overshoots"] == sum(1 for *_, out in log if out[0])
    for res, phi, (kept, new_res, new_phi) in log:
        if kept:
            assert new_res < res
            _, scale = sim.potential()
            assert new_phi <= phi + newton_module.ENERGY_NOISE * scale
    monkeypatch.setattr(quasi_static, "STAGNATION", float("inf"))  # the control: no settle
    bare, _ = _groove(device, hex_mesh, corner_down)
    without, bare_log = _load_step(bare, corner, monkeypatch)
    print(f"Newton iterations: {info['steps']} with {info['settled_overshoots']} settles, {without['steps']} without")
    assert without["converged"] and not bare_log
    assert info["steps"] < without["steps"]



def test_a_settle_either_guard_refuses_leaves_the_iterate_bit_for_bit(device, hex_mesh, corner_down):
    """The refused path: the same overshoot as above, judged against a potential 1 J
    below the iterate's (no move can reach it: the energy guard refuses) and then against
    a net force of 0 N (no move can beat it: the force guard refuses). Either way the
    iterate is restored bit for bit, and the net force returned and left in the Newton
    buffer are those evaluated there afresh (the potential returned is the one passed:
    the caller's, of the state left)."""
    sim, corner = _groove(device, hex_mesh, corner_down)
    bottom = 2 * H
    res, phi = _stepped(sim, corner, bottom - OVERSHOOT, bottom + OVERSHOOT)
    x_end = sim.model.positions.numpy().copy()
    r_end = sim._nb["r"].numpy().copy()
    for passed_res, passed_phi in ((res, phi - 1.0), (0.0, phi)):
        kept, out_res, out_phi = sim._settle_overshoots(1.0, 1e-6, passed_res, passed_phi)
        assert not kept and out_phi == passed_phi
        np.testing.assert_array_equal(sim.model.positions.numpy(), x_end)
        assert out_res == res  # re-evaluated at the restored iterate: the forces are a function of the positions
        np.testing.assert_array_equal(sim._nb["r"].numpy(), r_end)


def test_a_move_up_a_flank_against_its_force_is_no_overshoot(device, hex_mesh, corner_down):
    """The control for the start's test (f0 . dx > 0): a move away from the bottom line
    up one flank, the force pointing back along it at both ends (a vertex carried uphill
    by its neighbours), crossed no turn: nothing is bisected, bit for bit. Without the
    start's test the corner would be walked back to the move's start."""
    sim, corner = _groove(device, hex_mesh, corner_down)
    bottom = 2 * H
    res, phi = _stepped(sim, corner, bottom + OVERSHOOT, bottom + 3 * OVERSHOOT)
    assert sim._nb["r"].numpy()[corner, 0] < 0.0 and sim._nb["r_start"].numpy()[corner, 0] < 0.0
    before = sim.model.positions.numpy().copy()
    kept, out_res, out_phi = sim._settle_overshoots(1.0, 1e-6, res, phi)
    assert not kept and out_res == res and out_phi == phi
    np.testing.assert_array_equal(sim.model.positions.numpy(), before)


def test_the_line_start_force_is_the_iterates_after_a_refused_predictor(device, hex_mesh, corner_down,
                                                                        monkeypatch):
    """The settle reads the net force at each line's start ("r_start"): a predictor whose
    line search is refused after reading a trial's slope leaves "r" at that trial (the
    state restored). The first Newton line's "r_start" is still the start's net force,
    bit for bit as evaluated there afresh."""
    sim, corner = _groove(device, hex_mesh, corner_down)
    x = sim.model.positions.numpy().copy()
    x[corner, 0] += 1e-3
    sim.model.positions.assign(x)

    def refused(scale, h, phi0):  # what a refused line search does: a trial's slope read, the start restored
        start = sim.model.positions.numpy().copy()
        trial = start.copy()
        trial[corner, 0] -= 2e-4
        sim.model.positions.assign(trial)
        sim.newton_residual(h, 0.0, inertia=False)
        sim.model.positions.assign(start)
        return False, phi0

    seen = []
    original = sim._direction_with_staleness

    def direction(h):
        if not seen:
            r_start = sim._nb["r_start"].numpy().copy()
            sim.newton_residual(h, 0.0, inertia=False)
            seen.append((r_start, sim._nb["r"].numpy().copy()))
        return original(h)

    monkeypatch.setattr(sim, "_predict", refused)
    monkeypatch.setattr(sim, "_direction_with_staleness", direction)
    sim._solve_equilibrium(1e-7, 2, 1.0, None, predictor=1.0)
    r_start, at_start = seen[0]
    assert np.abs(at_start[corner]).max() > 0.0
    np.testing.assert_array_equal(r_start, at_start)
