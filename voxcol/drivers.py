"""Kinematic drivers: vertex sets moved along prescribed paths."""

from __future__ import annotations

import numpy as np
import warp as wp

from . import _checks
from .body import Body, reference_point, signed_volume
from .kernels import implicit as ik
from .kernels import integrate as integrate_kernels
from .kernels import pressure as pressure_kernels
from .terms import ForceTerm, JacobianKind, RankOne, summed_energy


class TranslationPath:
    """A piecewise-linear rigid translation through keyframes, held after the last.

    times: increasing keyframe times [s], the first at 0 or later (before it the
    displacement is the first keyframe's); displacements: (K, 3) offsets from the
    rest position [m] at those times.
    """

    def __init__(self, times, displacements):
        t = _checks.array("path times", times, shape=(None,), kind="float")
        d = _checks.array("path displacements", displacements, shape=(len(t), 3), kind="float")
        if len(t) == 0:
            raise ValueError("path times must hold at least one keyframe, got none")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError(f"path times must increase strictly, got {t.tolist()}")
        if t[0] < 0.0:
            raise ValueError(f"path times must not be negative, got {t[0]}")
        self.times = t
        self.displacements = d

    def displacement(self, time: float) -> np.ndarray:
        """Offset [m] at ``time`` [s]."""
        return np.array([np.interp(time, self.times, self.displacements[:, a]) for a in range(3)])

    def max_speed(self) -> float:
        """Largest speed along the path [m/s]."""
        if len(self.times) < 2:
            return 0.0
        v = np.diff(self.displacements, axis=0) / np.diff(self.times)[:, None]
        return float(np.linalg.norm(v, axis=1).max())

    @property
    def duration(self) -> float:
        """Time of the last keyframe [s]."""
        return float(self.times[-1])


class KinematicDriver:
    """Moves ``indices`` of ``body`` rigidly along ``path`` from their rest positions.

    The driver owns those vertices: the integrator leaves them alone, and after each
    substep they sit exactly on the path, with the velocity that took them there.
    """

    def __init__(self, body: Body, indices, path: TranslationPath, name: str = "driver"):
        idx = Body._as_indices(f"{name}: vertices", indices, body.num_vertices)
        if len(idx) == 0:
            raise ValueError(f"{name}: the driven vertex set is empty")
        self.body = body
        self.path = path
        self.name = name
        self.indices = wp.array(idx.astype(np.int32), dtype=wp.int32, device=body.device)
        body.mark_driven(idx)

    def force_terms(self) -> tuple:
        """A path adds no force: it moves its vertices (none of them free)."""
        return ()

    def set_time(self, time: float) -> None:
        """The path is a function of time alone: nothing to restore for a redone frame."""

    def metrics(self, time: float) -> dict:
        """Per-frame metrics row entries (keys without the driver's name)."""
        disp = self.path.displacement(time)
        return {"displacement_z_m": float(disp[2]), "displacement_m": float(np.linalg.norm(disp))}

    def prescribe(self, dv: wp.array, time_before: float, time_after: float) -> None:
        """The implicit step's velocity change of the driven vertices (global numbering
        ``dv``): the mean velocity over [time_before, time_after] [s] less theirs."""
        vel = (self.path.displacement(time_after) - self.path.displacement(time_before)) / (time_after - time_before)
        b = self.body
        wp.launch(ik.prescribe_driven, dim=self.indices.shape[0], device=b.device,
                  inputs=[self.indices, b.offset, wp.vec3(*vel), b.model.velocities, dv])

    def apply(self, time_before: float, time_after: float):
        """Put the vertices at path(time_after) [s], moving since time_before [s]."""
        d1 = self.path.displacement(time_after)
        d0 = self.path.displacement(time_before)
        v = (d1 - d0) / (time_after - time_before)
        wp.launch(
            integrate_kernels.drive_translation,
            dim=self.indices.shape[0],
            inputs=[self.indices, self.body.rest_positions, wp.vec3(*d1), wp.vec3(*v)],
            outputs=[self.body.positions, self.body.velocities],
            device=self.body.device,
        )


class FillSchedule:
    """Target fill volume [m^3] over time [s], linear between keyframes."""

    def __init__(self, times, volumes):
        t = _checks.array("schedule times", times, shape=(None,), kind="float")
        v = _checks.array("schedule volumes", volumes, shape=(len(t),), kind="float")
        if len(t) == 0:
            raise ValueError("schedule times must hold at least one keyframe, got none")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError(f"schedule times must increase strictly, got {t.tolist()}")
        if np.any(v <= 0.0):
            raise ValueError(f"schedule volumes must be positive, got {v.tolist()}")
        self.times, self.volumes = t, v

    def volume(self, time: float) -> float:
        """Target volume [m^3] at ``time`` [s]."""
        return float(np.interp(time, self.times, self.volumes))


class InflationDriver(ForceTerm):
    """Fills a closed shell by internal pressure that follows a target volume.

    Both a driver (its clock follows the run) and the fill pressure's force term.

    The pressure is that of a fill fluid of bulk modulus ``bulk_modulus`` [Pa]:
    p = K * (V_target(t) - V) / V_target, never negative, acting on the cavity's
    walls (``cavity_triangles``, facing out of the cavity). With K large against the
    tissue's load the cavity tracks its schedule to within p/K. Volume and pressure
    are computed on the device each substep; ``volume``/``pressure`` read them.

    The coupling's stiffness is the dense rank-one (K / V_target) g g^T (g = dV/dx),
    whose one mode has omega^2 = (K / V_target) sum |g_j|^2 / m_j: the explicit
    stability bound adds it (``stability_rows``), and the implicit integrator puts
    it in its system (``voxcol.implicit``).
    """

    def __init__(self, body: Body, cavity_triangles, schedule: FillSchedule, *, bulk_modulus: float,
                 name: str = "inflation"):
        tris = _checks.array(f"{name}: cavity triangles", cavity_triangles, shape=(None, 3), kind="int")
        if len(tris) == 0:
            raise ValueError(f"{name}: body {body.name!r} has no cavity to fill (is it a shell?)")
        self.body, self.schedule, self.name = body, schedule, name
        self.bulk_modulus = _checks.positive(f"{name}: bulk_modulus", bulk_modulus)
        d = body.device
        self.triangles = wp.array(tris.astype(np.int32), dtype=wp.int32, device=d)
        # The volume is summed about a point near the cavity (its rest box, rounded):
        # about the origin its triple products would carry float32's rounding of the
        # distance to it (-0.16 % of implant_inflate's cavity moved to (1, 1, 1) m).
        self.reference = reference_point(body.rest_positions.numpy()[np.unique(tris)])
        self._volume = wp.zeros(1, dtype=float, device=d)
        self._pressure = wp.zeros(1, dtype=float, device=d)
        self._time = 0.0
        self._grad = None  # dV/dx in the implicit operator's global numbering, once assembled
        # The Jacobian of a slack fill: 0 (its exact curvature), or the pushing side's
        # K / V_t where a quasi-static load step stalled at the kink (``stiff_side``).
        self.slack_stiffness = False

    jacobian_kind = JacobianKind.RANK_ONE

    def force_terms(self) -> tuple:
        return (self,)

    def prescribe(self, dv: wp.array, time_before: float, time_after: float) -> None:
        """A fill moves no vertex kinematically: nothing to prescribe."""

    def energy(self) -> float:
        """The fill fluid's energy [J] at the current cavity volume and the target of
        the driver's time (``pressure.fill_rule``: U = K (V_t - V)^2 / (2 V_t) below it)."""
        b, d = self.body, self.body.device
        volume = wp.zeros(1, dtype=float, device=d)
        energy = wp.zeros(1, dtype=float, device=d)
        wp.launch(pressure_kernels.accumulate_enclosed_volume, dim=self.triangles.shape[0],
                  inputs=[b.positions, self.triangles, wp.vec3(*self.reference)], outputs=[volume], device=d)
        wp.launch(pressure_kernels.fill_energy, dim=1, inputs=[volume, self.schedule.volume(self._time),
                                                              self.bulk_modulus, energy], device=d)
        return float(energy.numpy()[0])

    def stability_rows(self, body):
        """The fill's collective mode in the explicit bound. Its stiffness is the dense
        rank-one (K / V_t) g g^T (g = dV/dx), whose one eigenvalue of M^-1 K is
        omega^2 = (K / V_t) sum_j |g_j|^2 / m_j; by Weyl's inequality adding omega^2 to
        every vertex's bound of the other terms bounds the sum. g is an area, so a
        shell inflated from the cavity's rest volume V_0 to V_t has |g|^2 about
        (V_t / V_0)^(4/3) times its rest value, and omega^2 grows as V_t^(1/3): the
        bound takes the schedule's largest target (and the rest volume, if larger)."""
        if body is not self.body:
            return None
        tris = self.triangles.numpy()
        x = body.rest_positions.numpy().astype(np.float64)
        x -= x.mean(axis=0)  # g is translation invariant: keep the cross products small
        a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
        g = np.zeros_like(x)
        np.add.at(g, tris[:, 0], np.cross(b, c) / 6.0)
        np.add.at(g, tris[:, 1], np.cross(c, a) / 6.0)
        np.add.at(g, tris[:, 2], np.cross(a, b) / 6.0)
        rest_volume = signed_volume(x, tris)
        targets = np.asarray(self.schedule.volumes, dtype=np.float64)
        growth = np.maximum(targets / rest_volume, 1.0) ** (4.0 / 3.0)  # |g|^2 at each target's shape
        omega_squared = float(np.max(self.bulk_modulus / targets * growth)) * float(
            np.sum(np.einsum("ij,ij->i", g, g) / body.masses_np))
        return omega_squared * body.masses_np, 0.0

    def bodies(self) -> tuple:
        return (self.body,)

    def set_time(self, time: float):
        self._time = time

    def metrics(self, time: float) -> dict:
        """Per-frame metrics row entries: volume and target [ml], pressure [Pa]."""
        return {"volume_ml": self.volume * 1e6, "target_ml": self.schedule.volume(time) * 1e6,
                "pressure_Pa": self.pressure}

    def add_forces(self, measure: bool = True):
        """Adds the fill pressure into the body's forces (between springs and integration)."""
        b = self.body
        self._volume.zero_()
        n = self.triangles.shape[0]
        wp.launch(pressure_kernels.accumulate_enclosed_volume, dim=n,
                  inputs=[b.positions, self.triangles, wp.vec3(*self.reference)], outputs=[self._volume],
                  device=b.device)
        wp.launch(pressure_kernels.apply_fill_pressure, dim=n,
                  inputs=[b.positions, self.triangles, self._volume, self.schedule.volume(self._time), self.bulk_modulus],
                  outputs=[b.forces, self._pressure], device=b.device)

    def apply(self, time_before: float, time_after: float):
        self._time = time_after

    @property
    def volume_array(self) -> wp.array:
        """The device array (1,) holding the cavity volume [m^3] of the last force
        evaluation, for kernels that take it without a host read."""
        return self._volume

    @property
    def volume(self) -> float:
        """Cavity volume [m^3] at the last force evaluation."""
        return float(self._volume.numpy()[0])

    @property
    def pressure(self) -> float:
        """Fill pressure [Pa] at the last force evaluation."""
        return float(self._pressure.numpy()[0])

    # -- implicit: (K / V_t) g g^T while the fluid pushes, g = dV/dx ------------------
    def _implicit_arrays(self, op):
        if self._grad is None or self._grad.shape[0] != op.num_dofs:
            d = op.device
            self._grad = wp.zeros(op.num_dofs, dtype=wp.vec3, device=d)  # g in the global numbering
            self._coefficient = wp.zeros(1, dtype=float, device=d)
            self._dot = wp.zeros(1, dtype=float, device=d)

    def assemble(self, op, base, cm, ck, cc, forces=None):
        self._implicit_arrays(op)
        b, o = self.body, self.body.offset
        self._grad.zero_()
        wp.launch(ik.volume_gradient, dim=self.triangles.shape[0], inputs=[b.positions, self.triangles, o, self._grad],
                  device=op.device)
        wp.launch(ik.pressure_stiffness, dim=1, device=op.device,
                  inputs=[self._volume, self.schedule.volume(self._time), self.bulk_modulus,
                          1 if self.slack_stiffness else 0, self._coefficient])
        wp.launch(ik.pressure_diagonal, dim=b.num_vertices, inputs=[self._grad, self._coefficient, ck, o, op.pdiag],
                  device=op.device)

    def product_ops(self, op, thread, p, y, ck, cc, record):
        if thread:
            return []
        o, nv = self.body.offset, self.body.num_vertices
        return [op.now_or_later(self._dot.zero_, record),
                op.op(ik.volume_dot, nv, [self._grad, p, o, self._dot], record),
                op.op(ik.pressure_product, nv, [self._grad, self._dot, self._coefficient, ck, o, y], record)]

    def coarse(self, op, cm, ck, cc):
        """k (P^T g)(P^T g)^T, dense on the host: added to the coarse matrix there."""
        level = op.coarse_level
        gc = level.restricted(self._grad)
        level.host_updates.append(RankOne(ck * float(self._coefficient.numpy()[0]), gc))


class PlaneWall(ForceTerm):
    """A fixed rigid plane that keeps a body's surface on its positive side (penalty).

    A force term: one contact slot per surface vertex in the implicit operator.

    point [m] (world coordinates: the kernels get it less ``body.origin``), normal
    (normalised here), stiffness [N/m] and damping [N*s/m] per vertex.
    """

    def __init__(self, body: Body, point, normal, *, stiffness: float, damping: float = 0.0, name: str = "wall"):
        self.body, self.name = body, name
        self.point = _checks.vector3(f"{name}: point", point)
        n = _checks.vector3(f"{name}: normal", normal)
        if np.linalg.norm(n) == 0.0:
            raise ValueError(f"{name}: normal must not be zero, got {normal!r}")
        self.normal = n / np.linalg.norm(n)
        self.stiffness = _checks.positive(f"{name}: stiffness", stiffness)
        self.damping = _checks.non_negative(f"{name}: damping", damping)
        self.indices = body.surface_vertices
        self.force = wp.zeros(1, dtype=wp.vec3, device=body.device)  # summed over the calls since mean_force
        self.samples = 0
        self._unmeasured = wp.zeros(1, dtype=wp.vec3, device=body.device)

    def mean_force(self) -> np.ndarray:
        """Mean force [N] the wall exerted per call since the last ``mean_force``, and reset."""
        m = self.force.numpy()[0].astype(np.float64) / max(1, self.samples)
        self.force.zero_()
        self.samples = 0
        return m

    jacobian_kind = JacobianKind.SLOTS
    measures = True

    def bodies(self) -> tuple:
        return (self.body,)

    def add_forces(self, measure: bool = True):
        """Adds the wall's force into the body's forces; with ``measure`` also into the
        metric (``mean_force``): an implicit step measures at its end state only."""
        b = self.body
        wp.launch(pressure_kernels.apply_plane_wall, dim=self.indices.shape[0], inputs=[self.wall_arrays()],
                  outputs=[b.forces, self.force if measure else self._unmeasured], device=b.device)
        self.samples += 1 if measure else 0

    def wall_arrays(self) -> pressure_kernels.Wall:
        """What the wall's kernels read, at the body's current arrays."""
        w = pressure_kernels.Wall()
        w.indices, w.positions, w.velocities = self.indices, self.body.positions, self.body.velocities
        w.point, w.normal = wp.vec3(*(self.point - self.body.origin)), wp.vec3(*self.normal)
        w.stiffness, w.damping = float(self.stiffness), float(self.damping)
        return w

    def stability_rows(self, body):
        """2 k and 2 c on the body's surface vertices (one wall contact each)."""
        if body is not self.body:
            return None
        ks, cs = np.zeros(body.num_vertices), np.zeros(body.num_vertices)
        ks[body.surface_vertices_np] = 2.0 * self.stiffness
        cs[body.surface_vertices_np] = 2.0 * self.damping
        return ks, cs

    def slot_count(self) -> int:
        return int(self.indices.shape[0])

    def energy(self) -> float:
        """k d^2 / 2 [J] over the surface vertices behind the plane (``wall_rule``)."""
        return summed_energy(pressure_kernels.wall_energy, self.slot_count(), [self.wall_arrays()], self.body.device)

    def assemble(self, op, base, cm, ck, cc, forces=None):
        wp.launch(ik.wall_jacobians, dim=self.slot_count(), device=op.device,
                  inputs=[self.wall_arrays(), self.body.offset, base, ck, cc, op.contact_jac, op.pdiag])
