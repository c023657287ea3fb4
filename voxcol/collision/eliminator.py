"""CollisionEliminator (the interface) and the penalty rules "line", "plane3", "normal"
(vertex rules, a contact radius r); "surface" (vertex-triangle both ways, a contact
thickness) is in ``voxcol.collision.surface``.

Force law (all rules, see ``voxcol.kernels.penalty``)
----------------------------------------------------
For a contact with direction n (unit, out of body A) and overlap delta [m] the B
vertex gets

    f = (k * delta + c * max(0, -v_n)) n + f_friction,     A gets -f,

so the forces of every contact sum to zero. ``delta`` is max(0, r - d) for "line"
(r the contact radius, or the voxel diagonal sqrt(3)*v in "voxel" mode, where a pair
only shares a voxel); for "plane3" and "normal" it is r - s, s the signed distance
of the B vertex from A's tangent plane, so delta grows past r when the vertex went
through. Those two are weighted by a taper of the partner distance d (1 below
0.75 r, 0 at r) so that a contact does not switch on with a jump.

Choosing the radius: with the "line" rule a B vertex over the middle of an A cell
face is h/sqrt(2) from its four corners, where their forces are sideways only; a
radius r below about h lets it slip through the lattice, so take r >= h_A.

Choosing the stiffness k [N/m]
-----------------------------
The paper's one rule is that the contact force must beat the deformation forces. A
contact vertex that carries a load F [N] (its share of the weight pressing on it,
pressure times its surface area, or the push of the compressed springs behind it),
spread over P partners, settles at an overlap delta = F / (k P). Asking delta to be
a small fraction of the lattice spacing h gives the lower bound

    k >= F / (P * delta_max),      e.g. delta_max = h / 10.

The explicit integrator bounds it from above: by Gershgorin, a surface vertex of
mass m with spring row sum K_s = sum 2 k_t is stable for

    dt <= 2 / sqrt((K_s + 2 k P) / m),   i.e.   k <= (4 m / dt^2 - K_s) / (2 P).

``Collision.stability_stiffness()`` returns (k, P) and ``voxcol.simulator.Simulator``
adds 2 k P to the bound, so a k that is too stiff for dt is refused up front. In
practice k of one to ten times the largest spring stiffness at a vertex satisfies
both; the "line" rule is also stiff sideways, k delta / d, which stays below k while
d >= r/2. Damping c [N*s/m]: about 2 sqrt(k m) critically damps the bounce;
friction's regularisation acts like a tangential damper mu k delta / v_s, so keep
the slip speed v_s well above dt times that over m.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
import warp as wp

from .. import _checks
from ..kernels import geometry as geometry_kernels
from ..kernels import implicit as implicit_kernels
from ..kernels import penalty as penalty_kernels
from ..kernels.types import Eliminator
from ..terms import summed_energy
from .surface import DEFAULT_THICKNESS, SurfaceEliminator


@runtime_checkable
class CollisionEliminator(Protocol):
    """Removes detected contacts by adding forces into both bodies' ``forces``.

    ``apply`` also adds the same forces into ``record_a``/``record_b`` (vec3 [N] per
    vertex) so that the contact force of each vertex can be read back.
    For the implicit integrator it writes its Jacobian into ``slot_count(detector)``
    rows of the operator's contact slot table (``assemble``). ``uses_pairs``: whether
    it reads the detector's vertex pairs (else the detector only sorts A); ``check``:
    once per frame, True when the frame must be recomputed (the rule has adapted).
    """

    uses_pairs: bool

    name: str

    def apply(self, detector, body_a, body_b, record_a: wp.array, record_b: wp.array) -> None: ...

    def slot_count(self, detector) -> int: ...

    def assemble(self, op, collision, base: int, ck: float, cc: float) -> None: ...

    def energy(self, collision) -> float: ...

    def num_contacts(self, detector) -> int: ...

    def own_contacts(self, detector, body_a, body_b) -> tuple[np.ndarray, np.ndarray]: ...

    def check(self) -> bool: ...

    def detect(self, detector, body_a, body_b) -> None: ...

    def restored(self) -> None: ...


def penalty_parameters(stiffness, damping, friction, slip_speed, reach) -> penalty_kernels.Penalty:
    p = penalty_kernels.Penalty()
    p.stiffness = _checks.positive("stiffness", stiffness)
    p.damping = _checks.non_negative("damping", damping)
    p.friction = _checks.non_negative("friction", friction)
    p.slip_speed = _checks.positive("slip_speed", slip_speed)
    p.reach = _checks.positive("reach", reach)
    return p


class _Penalty:
    name = ""
    uses_pairs = True  # reads the detector's vertex pairs / nearest partners

    def __init__(self, stiffness, *, damping=0.0, friction=0.0, slip_speed=1.0e-3, reach, thickness=None,
                 a_thickness=None, margin=None):
        # thickness, a_thickness, margin: the surface rule's; the radius rules measure against reach.
        self.params = penalty_parameters(stiffness, damping, friction, slip_speed, reach)
        self._normals = None

    @property
    def stiffness(self) -> float:
        return float(self.params.stiffness)

    # -- the rule's kernels (``penalty.pair_rule`` dispatches on ``kind``) ----------------
    kind: Eliminator
    uses_normals = False  # the rule reads A's outward vertex normals

    def slot_count(self, detector) -> int:
        """Threads of the rule's kernels and slots of its Jacobian: one per B surface
        vertex (a subclass may say otherwise)."""
        return detector.num_b

    def pair_arrays(self, detector, body_a, body_b) -> penalty_kernels.PairArrays:
        """What the rule's kernels read, at the bodies' current positions (A's normals
        recomputed when the rule uses them)."""
        q = penalty_kernels.PairArrays()
        q.contacts = detector.contacts
        q.positions_a, q.velocities_a = body_a.positions, body_a.velocities
        q.positions_b, q.velocities_b = body_b.positions, body_b.velocities
        if self.uses_normals:
            q.normals_a = self.outward_normals(body_a)
        q.vertices_b = detector.vertices_b
        data = detector.data
        q.grid, q.bounds, q.sorted_a = data.grid, data.bounds, data.sorted
        q.p = self.params
        return q

    def apply(self, detector, body_a, body_b, record_a, record_b):
        n = self.slot_count(detector)
        if n:
            wp.launch(penalty_kernels.pair_forces, dim=n, device=body_a.device,
                      inputs=[int(self.kind), self.pair_arrays(detector, body_a, body_b)],
                      outputs=[body_a.forces, body_b.forces, record_a, record_b])

    def energy(self, collision) -> float:
        a, b, det = collision.body_a, collision.body_b, collision.detector
        return summed_energy(penalty_kernels.pair_energy, self.slot_count(det),
                             [int(self.kind), self.pair_arrays(det, a, b)], a.device)

    def assemble(self, op, collision, base, ck, cc):
        a, b, det = collision.body_a, collision.body_b, collision.detector
        wp.launch(implicit_kernels.pair_contact_jacobians, dim=self.slot_count(det), device=op.device,
                  inputs=[int(self.kind), self.pair_arrays(det, a, b), a.offset, b.offset, base, 1 if op.psd else 0,
                          ck, cc, op.contact_jac, op.pdiag])

    def outward_normals(self, body) -> wp.array:
        """Area-weighted outward vertex normals of ``body`` at its current positions
        (unnormalised, one kernel over its surface triangles)."""
        if self._normals is None or self._normals.shape[0] != body.num_vertices:
            self._normals = wp.zeros(body.num_vertices, dtype=wp.vec3, device=body.device)
        else:
            self._normals.zero_()
        if len(body.surface_triangles_np):
            wp.launch(geometry_kernels.accumulate_vertex_normals, dim=len(body.surface_triangles_np),
                      inputs=[body.positions, body.surface_triangles, self._normals], device=body.device)
        return self._normals

    def num_contacts(self, detector) -> int:
        return detector.num_contacts

    def own_contacts(self, detector, body_a, body_b) -> tuple[np.ndarray, np.ndarray]:
        """(A's vertices, B's vertices) found in contact by their own query, as (N,)
        bool: B's vertices with an A partner within the radius; none of A's (its
        vertices only take the reactions)."""
        own_b = np.zeros(body_b.num_vertices, dtype=bool)
        own_b[detector.pairs()[:, 1]] = True
        return np.zeros(body_a.num_vertices, dtype=bool), own_b

    def check(self) -> bool:
        return False

    def detect(self, detector, body_a, body_b) -> None:
        """The vertex rules read the detector's pairs and nearest partners: nothing more to find."""

    def restored(self) -> None:
        """The vertex rules keep nothing between detections: nothing to restart."""


class LineEliminator(_Penalty):
    """The paper's rule: along the line joining the two points of every pair."""

    kind = Eliminator.LINE
    name = "line"

    def slot_count(self, detector) -> int:
        return detector.capacity  # one slot per detected pair


class NormalEliminator(_Penalty):
    """Along A's outward normal at the nearest A surface vertex, with signed depth.

    One force per colliding B vertex; the nearest surface *vertex* (from the
    detector) and its area-weighted normal stand for the nearest surface point.
    """

    kind = Eliminator.NORMAL
    name = "normal"
    uses_normals = True


class Plane3Eliminator(_Penalty):
    """The paper's rule for the inflating implant: the plane of the three nearest A
    vertices (in the B vertex's voxel and its neighbours), oriented out of A by A's
    vertex normals; the reaction is split over the three by barycentric weights."""

    kind = Eliminator.PLANE3
    name = "plane3"
    uses_normals = True


# The registry, in the order of ``kernels.types.Eliminator``: the scene schema and
# ``Collision`` learn the eliminators' names from it. Adding a rule is an enum member,
# one class (here, or in its own module as ``surface``) and its entry here.
REGISTRY = {cls.name: cls for cls in sorted((LineEliminator, Plane3Eliminator, NormalEliminator, SurfaceEliminator),
                                            key=lambda c: c.kind)}
assert all(cls.name == cls.kind.name.lower() for cls in REGISTRY.values())
ELIMINATORS = tuple(REGISTRY)


def make_eliminator(name: str, stiffness, *, damping=0.0, friction=0.0, slip_speed=1.0e-3, reach,
                    thickness=DEFAULT_THICKNESS, a_thickness=None, margin=None):
    """The eliminator called ``name`` (a key of ``REGISTRY``); ``thickness``,
    ``a_thickness`` and ``margin`` [m] are the surface rule's (``voxcol.collision.surface``)."""
    if name not in REGISTRY:
        raise ValueError(f"eliminator must be one of {ELIMINATORS}, got {name!r}")
    return REGISTRY[name](stiffness, damping=damping, friction=friction, slip_speed=slip_speed, reach=reach,
                          thickness=thickness, a_thickness=a_thickness, margin=margin)


def partner_estimate(mode: str, eliminator: str, reach: float, spacing_a: float, spacing_b: float) -> int:
    """How many contacts one vertex can take part in at once (for the stability bound).

    A surface lattice of spacing h holds about pi rho^2 / h^2 vertices within rho of
    a point on it; one more covers the edges and corners where the surface folds.
    "line" in "radius" mode pairs with all of them (either side, so the finer lattice
    counts); the per-B-vertex rules give a B vertex one normal push, but an A vertex
    can be the partner of every B vertex around it (h_A/h_B)^2.
    """
    h = min(spacing_a, spacing_b)
    if eliminator == "surface":
        # Its own query (one triangle) plus every vertex of the other body whose
        # closest point lies on a triangle around it, both ways.
        return 2 + math.ceil(math.pi * (max(spacing_a, spacing_b) / h) ** 2)
    if eliminator == "line" and mode == "radius":
        return 1 + math.ceil(math.pi * (reach / h) ** 2)
    if eliminator == "line":
        return 1 + math.ceil(math.pi * (reach / spacing_b) ** 2)
    return 1 + math.ceil(math.pi * (0.5 * spacing_a / spacing_b) ** 2 + 1.0)
