"""Collision: the facade over one body pair's voxel grid, detector and eliminator."""

from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp

from .. import _checks
from ..body import Body
from ..terms import ForceTerm, JacobianKind
from . import face_size
from .detector import VoxelDetector
from .eliminator import ELIMINATORS, make_eliminator, partner_estimate
from .surface import DEFAULT_THICKNESS
from .initializer import DEFAULT_VOXEL_BUDGET, MODES, Initializer

log = logging.getLogger("voxcol.collision")


class GridOverflowError(RuntimeError):
    """Body A left its voxel grid and a grid that holds it would pass the voxel budget."""


FLOAT32_ULPS = 10  # the least thickness, in float32 spacings of the bodies' coordinates


def check_thickness(thickness: float, body_a, body_b, name: str = "thickness") -> None:
    """ValueError, naming the argument ``name``, when the surface rule's thickness
    [m] (``thickness`` or ``a_thickness``) is under FLOAT32_ULPS float32
    spacings at the largest coordinate of either body: a signed distance the rule
    measures there carries a rounding error of a few spacings, so a thinner band is
    noise (vertices flicker in and out of contact, or pass through)."""
    largest = max(float(np.abs(b.positions.numpy()).max(initial=0.0)) for b in (body_a, body_b))
    least = FLOAT32_ULPS * float(np.spacing(np.float32(largest)))
    if thickness < least:
        raise ValueError(f"{name} {thickness:g} m is below the float32 resolution of the bodies' coordinates "
                         f"({FLOAT32_ULPS} x {least / FLOAT32_ULPS:.3g} m at |x| up to {largest:.3g} m): take at "
                         f"least {least:.3g} m")


class Collision(ForceTerm):
    """Contact between two bodies: A owns the voxel grid, B's vertices are tested.

    A force term (``voxcol.terms``): its forces are the eliminator's, its implicit
    Jacobian the eliminator's contact slots.

    body_a, body_b: ``voxcol.Body`` on the same device (A is usually the stiffer or
        the smaller body: its box sizes the grid);
    radius: contact radius r [m]: vertices closer than r are in contact;
    stiffness: penalty stiffness k [N/m] (see ``voxcol.collision.eliminator`` for how
        to choose it against the stability limit); damping: c [N*s/m] on the approach
        speed; friction: Coulomb mu [-]; slip_speed: its regularisation [m/s];
    voxel_size, power_of_two, half, growth, extent, voxel_budget: the grid, see
        ``Initializer``; mode: "radius" or "voxel" (``VoxelDetector``);
    eliminator: "line", "plane3", "normal" (vertex rules: contact within r) or
        "surface" (vertex-triangle both ways within ``thickness``, see
        ``voxcol.collision.surface``; r then sizes the grid: at least the search band
        plus B's largest triangle reach, see ``check_radius``); thickness: the surface
        rule's contact thickness delta [m]; a_thickness: A's vertices' own, delta_A [m]
        (default delta / 2, ``surface.default_a_thickness``; delta for one thickness
        both ways); margin: its initial detection margin [m]
        (default delta); capacity: pairs held per substep (grown on overflow, see
        ``check_overflow``);
    check_radius: refuse (ValueError) a radius below what a vertex rule needs on A's
        measured surface faces (``voxcol.collision.face_size``: r >= sqrt(2) rho for
        "line", r >= rho for "plane3" and "normal", rho the largest distance from a
        face centre of A to its corners), or, for "surface", below its search band
        plus B's largest triangle reach; False for hand-placed test geometry;
        copy_positions: keep A's positions in voxel order for the query.

    Per substep the simulator calls ``apply()`` after the spring forces; once per
    frame it calls ``check_overflow()`` and recomputes the frame when that is True:
    when the pair capacity overflowed, and when a vertex of A left the grid (the
    grid is then regrown to hold A, see ``Initializer.regrow``), so that no frame is
    kept with contacts missed. ``a_outside_grid`` is the count of the last frame.
    """

    def __init__(self, body_a, body_b, radius, *, stiffness, damping=0.0, friction=0.0, slip_speed=1.0e-3,
                 voxel_size=None, power_of_two: bool = True, half: bool = False, mode: str = "radius",
                 eliminator: str = "line", growth=1.0, extent=None, voxel_budget=DEFAULT_VOXEL_BUDGET,
                 capacity=None, copy_positions: bool = True, thickness=DEFAULT_THICKNESS, a_thickness=None,
                 margin=None, check_radius: bool = True):
        for label, body in (("body_a", body_a), ("body_b", body_b)):
            if not isinstance(body, Body):
                raise ValueError(f"{label} must be a voxcol.Body, got {type(body).__name__}")
        if body_a is body_b:
            raise ValueError(f"body_a and body_b must be two different bodies, got {body_a.name!r} twice")
        if body_a.device != body_b.device:
            raise ValueError(f"body_a and body_b must be on one device, got {body_a.device} and {body_b.device}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if eliminator not in ELIMINATORS:
            raise ValueError(f"eliminator must be one of {ELIMINATORS}, got {eliminator!r}")
        if capacity is not None:
            capacity = _checks.positive_int("capacity", capacity)
        self.body_a, self.body_b = body_a, body_b
        self.name = f"{body_a.name}-{body_b.name}"
        self.radius = _checks.positive("radius", radius)
        if not isinstance(check_radius, bool):
            raise ValueError(f"check_radius must be True or False, got {check_radius!r}")
        self.mode = mode
        self.initializer = Initializer(radius, voxel_size=voxel_size, power_of_two=power_of_two, half=half,
                                       growth=growth, extent=extent, voxel_budget=voxel_budget, mode=mode,
                                       copy_positions=copy_positions)
        self.detector = VoxelDetector(self.initializer.build(body_a, body_b), body_a.surface_vertices,
                                      body_b.surface_vertices, radius, mode=mode, capacity=capacity)
        self.detector.warn_outside = False  # check_overflow regrows the grid instead
        self.grid_growths = 0
        self.a_outside_grid = 0
        self._outside_in_frame = 0
        # In "voxel" mode a pair only shares a voxel, so overlap is measured against
        # the farthest two points of one voxel can be: its diagonal.
        self.reach = self.radius if mode == "radius" else math.sqrt(3.0) * self.data.voxel_size
        self.eliminator = make_eliminator(eliminator, stiffness, damping=damping, friction=friction,
                                          slip_speed=slip_speed, reach=self.reach, thickness=thickness,
                                          a_thickness=a_thickness, margin=margin)
        if eliminator == "surface":
            # Each by its own name: a thickness the user gave would otherwise be refused as
            # the default a_thickness (its half) it implies.
            check_thickness(self.eliminator.thickness, body_a, body_b)
            check_thickness(self.eliminator.a_thickness, body_a, body_b, name="a_thickness")
        if check_radius:  # after the arguments' own checks, so that their errors come first
            face_size.check_radius(self.radius, eliminator, body_a, mode)
            if eliminator == "surface":  # below it the rule misses B's triangles, silently
                face_size.check_surface_radius(self.radius, self.eliminator.band, body_b)
        d = body_a.device
        self.contact_force_a = wp.zeros(body_a.num_vertices, dtype=wp.vec3, device=d)
        self.contact_force_b = wp.zeros(body_b.num_vertices, dtype=wp.vec3, device=d)
        self._seen = None  # (key, A's and B's positions) of the last detection (``_detected_here``)
        if eliminator == "surface":
            self.eliminator.baseline(self.detector, body_a, body_b)

    # -- the substep --------------------------------------------------------------
    def apply(self) -> None:
        """Detect at the current positions and add the contact forces [N] into
        ``body_a.forces`` and ``body_b.forces`` (no host synchronisation on CUDA)."""
        if self._detected_here():
            self.contact_force_a.zero_()
            self.contact_force_b.zero_()
            self.eliminator.forces(self.body_a, self.body_b, self.contact_force_a, self.contact_force_b)
            return
        self.detector.detect(self.body_a.positions, self.body_b.positions, query=self.eliminator.uses_pairs)
        self.contact_force_a.zero_()
        self.contact_force_b.zero_()
        self.eliminator.apply(self.detector, self.body_a, self.body_b, self.contact_force_a, self.contact_force_b)
        self._remember_detection()

    # -- the detection kept while the positions stay ----------------------------------
    def _detection_key(self):
        """What a surface rule's detection depends on besides the positions: the grid
        (replaced when regrown) and the rule's ``detection_key`` (its band: the margin
        grows; its law)."""
        return (id(self.detector.data), self.eliminator.detection_key())

    def _detected_here(self) -> bool:
        """True when the last detection was made at these very positions (bitwise) with
        the same grid, band and law, so a new one would find the same hits: on the CPU,
        surface rule only. A Newton iteration detects at its accepted trial point
        (the energy), then again for the net force and for the direction's forces:
        12-13 ms each on implant_inflate, two of every three. The motion record that
        ``check`` reads is unchanged by a detection at the same positions (the
        largest move since the last one is 0), so skipping it changes nothing."""
        seen = self._seen
        if seen is None:
            return False
        key, xa, xb = seen
        return (key == self._detection_key() and np.array_equal(self.body_a.positions.numpy(), xa)
                and np.array_equal(self.body_b.positions.numpy(), xb))

    def _remember_detection(self):
        if self.body_a.device.is_cpu and hasattr(self.eliminator, "detection_key"):
            self._seen = (self._detection_key(), self.body_a.positions.numpy().copy(),
                          self.body_b.positions.numpy().copy())

    def _forget_detection(self):
        self._seen = None

    # -- as a force term ------------------------------------------------------------
    jacobian_kind = JacobianKind.SLOTS

    def bodies(self) -> tuple:
        return (self.body_a, self.body_b)

    def add_forces(self, measure: bool = True) -> None:
        self.apply()

    def stability_rows(self, body):
        """2 k P on every surface vertex of either body (and 2 c P of damping), P the
        partners a vertex can have (``stability_stiffness``)."""
        if body is not self.body_a and body is not self.body_b:
            return None
        k, partners = self.stability_stiffness()
        c, _ = self.stability_damping()
        ks, cs = np.zeros(body.num_vertices), np.zeros(body.num_vertices)
        ks[body.surface_vertices_np] = 2.0 * k * partners
        cs[body.surface_vertices_np] = 2.0 * c * partners
        return ks, cs

    def energy(self) -> float:
        """Penalty energy [J] of the contacts at the current positions (detected anew;
        see each eliminator's rule for what its energy holds fixed)."""
        if not self._detected_here():
            self.detector.detect(self.body_a.positions, self.body_b.positions, query=self.eliminator.uses_pairs)
            self.eliminator.detect(self.detector, self.body_a, self.body_b)
            self._remember_detection()
        return self.eliminator.energy(self)

    def restored(self) -> None:
        """Called when the bodies were put back to a frame's start to recompute it."""
        self._forget_detection()
        self.eliminator.restored()

    def slot_count(self) -> int:
        return self.eliminator.slot_count(self.detector)

    def assemble(self, op, base, cm, ck, cc, forces=None):
        self.eliminator.assemble(op, self, base, ck, cc)

    def check_overflow(self) -> bool:
        """Once per frame: True when the pair capacity overflowed in the frame (it has
        been doubled), a vertex of A left the grid (the grid has been regrown) or the
        eliminator adapted (the surface rule's margin), each logged; the caller must
        then restore and recompute the frame.

        ``a_outside_grid`` becomes, once a frame is kept, the most A vertices outside
        the grid in one substep of that frame as first computed, before any regrowth
        (the frame as kept has none). A non-finite box of A is left alone: that is a
        blow-up, for the caller's check. GridOverflowError when the grid that would
        hold A passes the voxel budget."""
        capacity = self.detector.check_overflow() | self.eliminator.check()
        if capacity:
            self._forget_detection()
        outside = self.detector.outside_a
        self._outside_in_frame = max(self._outside_in_frame, outside)
        regrown = outside > 0 and self._regrow()
        if not (capacity or regrown):
            self.a_outside_grid, self._outside_in_frame = self._outside_in_frame, 0
        return capacity or regrown

    def _regrow(self) -> bool:
        box = self.detector.box_max
        if not np.all(np.isfinite(box)):
            return False
        old = self.data
        try:
            new = self.initializer.regrow(old, box)
        except ValueError as e:
            raise GridOverflowError(f"body A {self.body_a.name!r} left its voxel grid and its box reached "
                                    f"{np.round(box, 6).tolist()} m: {e}") from None
        self.detector.set_data(new)
        self._forget_detection()
        self.grid_growths += 1
        log.info("%d vertices of body A %r left its voxel grid %s (its box reached %s m): grown to %s, "
                 "recomputing the frame", self.detector.outside_a, self.body_a.name, old,
                 np.round(box, 4).tolist(), new)
        return True

    @property
    def data(self):
        """The pair's VoxelData (replaced by a larger one when A outgrows it)."""
        return self.detector.data

    # -- read access ---------------------------------------------------------------
    @property
    def num_contacts(self) -> int:
        """Pairs found in the last substep (the surface rule: vertices of either body
        within the thickness of the other surface)."""
        return self.eliminator.num_contacts(self.detector)

    def own_contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """(A's, B's) vertices found in contact by their own query in the last
        detection, (N,) bool each (the rule's ``own_contacts``)."""
        return self.eliminator.own_contacts(self.detector, self.body_a, self.body_b)

    def contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """(pairs (K, 2) int64 rows (index in A, index in B), distances (K,) [m])."""
        return self.detector.pairs(), self.detector.distances()

    def total_contact_force(self) -> tuple[np.ndarray, np.ndarray]:
        """Sum [N] of the contact forces on A and on B in the last substep."""
        fa = self.contact_force_a.numpy().astype(np.float64).sum(axis=0)
        fb = self.contact_force_b.numpy().astype(np.float64).sum(axis=0)
        return fa, fb

    def stability_stiffness(self) -> tuple[float, int]:
        """(contact stiffness k [N/m], partners P): a surface vertex may feel up to
        P contacts of stiffness k at once; the simulator adds 2 k P to its Gershgorin
        row sum."""
        partners = partner_estimate(self.mode, self.eliminator.name, self.reach,
                                    float(self.body_a.spacing), float(self.body_b.spacing))
        return self.eliminator.stiffness, partners

    def stability_damping(self) -> tuple[float, int]:
        """(contact damping c [N*s/m], partners P): adds 2 c P to the damping row sum
        of the stability bound, as ``stability_stiffness`` does for k."""
        _, partners = self.stability_stiffness()
        return float(self.eliminator.params.damping), partners

    def __repr__(self) -> str:
        return (f"Collision({self.body_a.name!r} vs {self.body_b.name!r}: r={self.radius:.4g} m, mode={self.mode}, "
                f"eliminator={self.eliminator.name}, {self.data})")
