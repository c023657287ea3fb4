"""The "surface" eliminator: vertex-triangle contact both ways at the bodies' surfaces.

Each surface vertex of B is tested against A's surface triangles and each surface
vertex of A against B's, through the pair's one voxel grid (fixed to A, covering
its region of interest): the detector sorts A's surface vertices into it, this rule
sorts B's into the same grid (vertices outside it are left out), and a triangle is
found through its corners (``voxcol.kernels.surface``: complete for triangles of any
current size). The force law, its C2 energy and the Jacobian are in that module.

Choosing the thickness delta [m] and the stiffness k [N/m]
---------------------------------------------------------
Contact acts while a vertex is closer than delta to the other surface; bodies come
to rest at most delta apart, so take delta well under the accuracy wanted (default
0.2 mm). A vertex carrying a load F [N] (pressure times its share of the surface
area, e.g. p h^2) settles at the gap d = delta - sqrt(2 delta F / k) while
F < k delta / 2, and goes through the surface past that; so take

    k >= 2 F / delta      (k delta / 2 = the largest load held without penetration),

e.g. k = 4 F / delta keeps every loaded vertex in the outer 30 % of the thickness.
Both directions act where both surfaces are fine enough, so a flat contact of two
similar lattices is held by about twice that. The implicit integrator takes such
stiffness at any step; the explicit one bounds it as the other rules (2 k P in the
Gershgorin row, ``Collision.stability_stiffness``).

Two thicknesses
---------------
``thickness`` delta is B's (the tissue's vertices on A's triangles) and ``a_thickness``
delta_A <= delta A's (A's vertices on B's triangles), each direction with its own law
(``side_law``). With one thickness both directions claim a flat contact of two
lattices whose vertices do not line up: A's vertices reach delta of B's triangles
first, carry the load, and B's surface, held only at those points, tents between
them, its vertices off A's surface by up to 2 delta (``cylinder_press``, frame 15: 52
of the tissue's 59 force-carrying vertices took only a corner's share, 96 % of the
force, 0.42 mm off the indenter). With delta_A < delta, B's vertices come to rest
within delta of A first and carry a flat contact; A's vertices act where they reach
closer than delta_A, at A's convex corners, so none still passes through B's faces. A
vertex of A then holds F < k delta_A / 2 without penetration (take k >= 2 F / delta_A
for A's most loaded corner).

The default is delta_A = A_THICKNESS_FRACTION * delta = delta / 2 (``a_thickness``
None here, in ``Collision`` and ``make_eliminator``, and a scene that leaves
``collisions.NAME.a_thickness`` out), the bundled scenes' value, so that a new scene
or script gets their flat contact. Measured on ``cylinder_press`` (the tissue's
force-carrying gap over all frames, median / p95): delta_A = delta 0.339 / 0.705 mm,
delta / 2 0.236 / 0.581 mm; delta / 4 was worse (a force spike at the press's stop,
0.26 % of the indenter 0.003 mm inside the tissue). One thickness both ways is still
``a_thickness = thickness``, given explicitly.

The grid
--------
Only vertices inside the pair's grid take part as triangle corners (the grid covers
A's box plus the radius r, or the half facing B): B's triangles are found from an A
vertex through corners inside the grid, so r should exceed the reach band + R of B's
triangles (R ~ h_B / sqrt 2 on a regular lattice, more on a mapped or stretched one);
r ~ the larger spacing does.

Detection margin
----------------
Detection runs at every force evaluation over the band delta + m (m the margin,
initially delta): a vertex whose surface is within delta when the step starts is
found, and so is one that went through by less than m in the last step. Each
detection records the largest motion of a surface vertex of either body since the
previous one; when two of them together exceed m (the pair's relative motion can),
``check`` doubles m until it holds, logs it, and has the frame recomputed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import warp as wp

from .. import _checks
from ..kernels import surface as surface_kernels
from ..kernels import surface_hessian as surface_hessian_kernels
from ..kernels import voxel_grid as grid_kernels
from ..kernels.types import Eliminator
from .voxel_data import VoxelData

log = logging.getLogger("voxcol.collision")

DEFAULT_THICKNESS = 2.0e-4  # [m]
# delta_A / delta where a_thickness is not given: half, as measured ("Two thicknesses").
A_THICKNESS_FRACTION = 0.5


def default_a_thickness(thickness: float) -> float:
    """delta_A [m] of a pair whose ``a_thickness`` is not given: A_THICKNESS_FRACTION
    times its ``thickness`` delta [m] (the rule's one statement of the default)."""
    return A_THICKNESS_FRACTION * thickness


def incident_triangles(triangles: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (V+1,), triangle ids): CSR of the triangles incident to each vertex."""
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    vert = tris.reshape(-1)
    tri_of = np.repeat(np.arange(len(tris)), 3)
    order = np.argsort(vert, kind="stable")
    counts = np.bincount(vert, minlength=num_vertices)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return offsets, tri_of[order].astype(np.int32)


def new_hits(n: int, device) -> "surface_kernels.Hits":
    """``surface.Hits`` for n query vertices, none with a hit."""
    d = device
    h = surface_kernels.Hits()
    h.triangle = wp.full(n, -1, dtype=wp.int32, device=d)
    h.w = wp.zeros(n, dtype=wp.vec3, device=d)
    h.n = wp.zeros(n, dtype=wp.vec3, device=d)
    h.d = wp.zeros(n, dtype=float, device=d)
    h.region = wp.zeros(n, dtype=wp.int32, device=d)
    h.alt = wp.full(n, -1, dtype=wp.int32, device=d)
    h.alt_w = wp.zeros(n, dtype=wp.vec3, device=d)
    h.alt_n = wp.zeros(n, dtype=wp.vec3, device=d)
    h.alt_d = wp.zeros(n, dtype=float, device=d)
    h.alt_edge = wp.zeros(n, dtype=wp.vec2i, device=d)
    h.alt_t = wp.zeros(n, dtype=float, device=d)
    h.alt_m = wp.zeros(n, dtype=wp.vec3, device=d)
    h.alt_s = wp.zeros(n, dtype=float, device=d)
    h.alt_ba = wp.zeros(n, dtype=float, device=d)
    h.alt_bb = wp.zeros(n, dtype=float, device=d)
    h.alt_region = wp.zeros(n, dtype=wp.int32, device=d)
    return h


# Fewer queries than this run on one thread: the fork-join (~10-20 us) would cost about
# what the second thread saves.
MIN_SPLIT_QUERIES = 256


class _Side:
    """One direction's data: the triangle body, its CSR, its reach and the hits of
    the other body's surface vertices."""

    def __init__(self, tri_body, query_body):
        d = tri_body.device
        offsets, incident = incident_triangles(tri_body.surface_triangles_np, tri_body.num_vertices)
        s = surface_kernels.TriangleSide()
        s.triangles = wp.array(tri_body.surface_triangles_np.astype(np.int32), dtype=wp.vec3i, device=d)
        s.incident_offsets = wp.array(offsets, dtype=wp.int32, device=d)
        s.incident = wp.array(incident if len(incident) else np.zeros(1, np.int32), dtype=wp.int32, device=d)
        self.side = s
        self.num_triangles = len(tri_body.surface_triangles_np)
        self.tri_body, self.query_body = tri_body, query_body
        self.queries = query_body.surface_vertices
        self.num_queries = len(query_body.surface_vertices_np)
        n = max(self.num_queries, 1)
        self.hits = new_hits(n, d)
        self.reach = wp.zeros(1, dtype=float, device=d)
        self.energies = wp.zeros(n, dtype=float, device=d)  # energy()'s per-vertex scratch [J]

    def query(self, data, sorted_side, band: float, law, cell_of=None, pool=None):
        """The query body's surface vertices against the triangles found through the
        triangle body's vertices in ``sorted_side``; ``cell_of`` (per triangle-body
        surface vertex, -1 outside the grid) limits the reach to the triangles at
        corners inside the grid (what a query can find) instead of all of them; ``law``
        (``SurfaceLaw``) says whether to seek crease partners; ``pool`` (a
        ``WorkerPool``, CPU) splits the queries over its threads, thread k taking
        queries k, k + T, ... (each query is written by one thread alone and reads
        nothing another writes, so the hits are the same bit for bit)."""
        d = self.tri_body.device
        wp.launch(surface_kernels.reset_reach, dim=1, inputs=[self.reach, band], device=d)
        if cell_of is not None:
            n = self.tri_body.surface_vertices.shape[0]
            if n:
                wp.launch(surface_kernels.accumulate_reach_in_grid, dim=n, device=d,
                          inputs=[self.side, self.tri_body.positions, cell_of, self.tri_body.surface_vertices, band,
                                  self.reach])
        elif self.num_triangles:
            wp.launch(surface_kernels.accumulate_reach, dim=self.num_triangles, device=d,
                      inputs=[self.side, self.tri_body.positions, band, self.reach])
        if not self.num_queries:
            return
        inputs = [data.grid, data.bounds, sorted_side, self.side, self.tri_body.positions, self.query_body.positions,
                  self.queries, self.reach, band, law, self.hits]
        n = self.num_queries
        if pool is None or pool.size == 1 or n < MIN_SPLIT_QUERIES:
            wp.launch(surface_kernels.surface_query, dim=n, inputs=inputs + [0, 1], device=d)
            return
        stride = pool.size
        pool.run([lambda k=k: wp.launch(surface_kernels.surface_query, dim=len(range(k, n, stride)),
                                        inputs=inputs + [k, stride], device=d) for k in range(stride)])


@dataclass
class _Binding:
    """What a surface rule builds on its first detection with a detector: B's sort into
    A's grid (replaced when A's grid regrows), both directions, the motion baseline
    and its device scratch."""

    detector: object
    grid_b: VoxelData
    to_b: "_Side"  # B's vertices against A's triangles
    to_a: "_Side"  # A's vertices against B's triangles
    previous: list  # [A's, B's] surface positions at the last detection
    moved: wp.array  # (2,) largest motion of each body's surface since then [m]
    count: wp.array  # (1,) scratch of num_contacts

    @property
    def sides(self) -> tuple:
        return (self.to_b, self.to_a)


class SurfaceEliminator:
    """Vertex-triangle penalty both ways (see the module docstring).

    stiffness: k [N/m]; damping: c [N*s/m] on the approach speed; friction: mu [-];
    slip_speed: [m/s]; thickness: delta [m], for B's vertices against A's triangles;
    a_thickness: delta_A [m] for A's vertices against B's triangles, 0 < delta_A <= delta
    (default ``default_a_thickness(delta)`` = delta / 2; delta for one thickness both
    ways; see "Two thicknesses" in the module docstring); margin: the initial detection
    margin m [m] (default delta); reach: unused (the radius rules' overlap distance).
    """

    kind = Eliminator.SURFACE
    name = "surface"
    uses_pairs = False  # the detector's vertex pairs are not needed, only A's sort

    def __init__(self, stiffness, *, damping=0.0, friction=0.0, slip_speed=1.0e-3, reach=None,
                 thickness=DEFAULT_THICKNESS, a_thickness=None, margin=None):
        law = surface_kernels.SurfaceLaw()
        law.stiffness = _checks.positive("stiffness", stiffness)
        law.damping = _checks.non_negative("damping", damping)
        law.friction = _checks.non_negative("friction", friction)
        law.slip_speed = _checks.positive("slip_speed", slip_speed)
        law.thickness = _checks.positive("thickness", thickness)
        law.crease_blend = 0  # on for quasi-static load steps (``QuasiStatic.solve_equilibrium``)
        self.law = law  # B's vertices on A's triangles; A's on B's take a copy with a_thickness (side_law)
        self.a_thickness = (default_a_thickness(float(law.thickness)) if a_thickness is None
                            else _checks.positive("a_thickness", a_thickness))
        if self.a_thickness > law.thickness:
            raise ValueError(f"a_thickness must not exceed thickness ({law.thickness!r} m), got {self.a_thickness!r}")
        self._law_a, self._law_a_key = None, None
        self.params = law  # what Collision.stability_damping reads
        self.margin = law.thickness if margin is None else _checks.positive("margin", margin)
        self.margin_growths = 0
        self._pair = None
        # A callable returning a ``WorkerPool`` to split the queries over (CPU), or None:
        # set by the implicit simulator, whose calls come from its own thread alone (the
        # explicit step detects inside a pool job, where a nested fork-join would wait
        # on itself).
        self.query_pool = None

    @property
    def stiffness(self) -> float:
        return float(self.law.stiffness)

    @property
    def thickness(self) -> float:
        return float(self.law.thickness)

    def side_law(self, side) -> "surface_kernels.SurfaceLaw":
        """The law of one direction: ``law`` for B's vertices on A's triangles, and for
        A's on B's a copy of it with ``a_thickness`` (rebuilt when a field of ``law``
        changed, so a change of its stiffness or blend reaches both directions)."""
        if side is self._pair.to_b or self.a_thickness == self.law.thickness:
            return self.law
        key = tuple(getattr(self.law, name) for name in self.law._cls.vars) + (self.a_thickness,)
        if key != self._law_a_key:
            law_a = surface_kernels.SurfaceLaw()
            for name in self.law._cls.vars:
                setattr(law_a, name, getattr(self.law, name))
            law_a.thickness = self.a_thickness
            self._law_a, self._law_a_key = law_a, key
        return self._law_a

    def side_thickness(self, side) -> float:
        """delta [m] of one direction: its law's (``side_law``)."""
        return float(self.side_law(side).thickness)

    @property
    def band(self) -> float:
        """delta + margin [m]: the distance within which a triangle is searched."""
        return self.thickness + self.margin

    def _bind(self, detector, body_a, body_b):
        """Built on first use: B's sort into A's grid, both directions' data."""
        if self._pair is not None and self._pair.detector is detector:
            if self._pair.grid_b.dims == detector.data.dims and self._pair.grid_b.shift == detector.data.shift:
                return self._pair
            # A's grid was regrown: B's sort follows it (the rest is kept)
            data = detector.data
            grid_b = VoxelData(data.dims, data.shift, data.voxel_size, len(body_b.surface_vertices_np),
                               copy_positions=True, device=body_a.device)
            self._pair.grid_b = grid_b
            return self._pair
        data = detector.data
        grid_b = VoxelData(data.dims, data.shift, data.voxel_size, len(body_b.surface_vertices_np),
                           copy_positions=True, device=body_a.device)
        to_b = _Side(body_a, body_b)  # B's vertices against A's triangles
        to_a = _Side(body_b, body_a)  # A's vertices against B's triangles
        d = body_a.device
        verts = [body_a.surface_vertices, body_b.surface_vertices]
        previous = [wp.zeros(max(len(b.surface_vertices_np), 1), dtype=wp.vec3, device=d) for b in (body_a, body_b)]
        for v, prev, body in zip(verts, previous, (body_a, body_b)):
            if v.shape[0]:
                wp.launch(surface_kernels.copy_listed, dim=v.shape[0], inputs=[body.positions, v, prev], device=d)
        self._pair = _Binding(detector, grid_b, to_b, to_a, previous, wp.zeros(2, dtype=float, device=d),
                              wp.zeros(1, dtype=wp.int32, device=d))
        self._fresh = False
        return self._pair

    def baseline(self, detector, body_a, body_b) -> None:
        """Start the motion baseline at the bodies' positions now (the Collision does
        at its creation), so the first detection counts whatever moved before it: a
        load step moves its drivers at once, and a first punch jump of 0.58 mm (a
        flat punch on a 1.67 mm slab) was never measured and left the slab's vertices
        under it beyond the band, out of contact."""
        self._bind(detector, body_a, body_b)

    def detect(self, detector, body_a, body_b):
        """Both directions' closest triangles at the current positions (A's sort is
        the detector's, run just before)."""
        p = self._bind(detector, body_a, body_b)
        grid_b, to_b, to_a, previous, moved = p.grid_b, p.to_b, p.to_a, p.previous, p.moved
        data, d = detector.data, body_a.device
        for k, body in enumerate((body_a, body_b)):
            n = len(body.surface_vertices_np)
            if n:
                kernel = surface_kernels.copy_listed if self._fresh else surface_kernels.max_displacement
                args = [body.positions, body.surface_vertices, previous[k]]
                if not self._fresh:
                    args.append(moved[k:k + 1])
                wp.launch(kernel, dim=n, inputs=args, device=d)
        self._fresh = False
        nb = len(body_b.surface_vertices_np)
        grid_b.counts.zero_()
        if nb:
            wp.launch(grid_kernels.count_vertices, dim=nb, device=d,
                      inputs=[data.grid, data.bounds, body_b.positions, body_b.surface_vertices, grid_b.counts,
                              grid_b.cell_of, grid_b.rank, -1, grid_b.dropped, -1, 0, grid_b.escapes,
                              grid_b.escapes_max, grid_b.box_max])  # B's escapes are its own scratch
            wp.utils.array_scan(grid_b.counts, grid_b.offsets, inclusive=False)
            wp.launch(grid_kernels.scatter_vertices, dim=nb, device=d,
                      inputs=[body_b.positions, body_b.surface_vertices, grid_b.cell_of, grid_b.rank,
                              grid_b.offsets, 1],
                      outputs=[grid_b.sorted_index, grid_b.sorted_positions])
        pool = self.query_pool() if self.query_pool is not None else None
        to_b.query(data, data.sorted, self.band, self.side_law(to_b), pool=pool)
        # B's triangles: the reach of those at corners in the grid only (B is the large
        # body; A's few triangles are all measured).
        to_a.query(data, grid_b.sorted, self.band, self.side_law(to_a), cell_of=grid_b.cell_of if nb else None,
                   pool=pool)

    # -- the eliminator interface -----------------------------------------------------
    def apply(self, detector, body_a, body_b, record_a, record_b):
        self.detect(detector, body_a, body_b)
        self.forces(body_a, body_b, record_a, record_b)

    def detection_key(self) -> tuple:
        """What a detection reads besides the positions and the grid: the band and every
        field of the law (conservative: a field the query does not read only costs a
        detection when it changes). ``Collision`` skips a detection where this, the
        grid and the positions are those of the last one."""
        return (self.band, self.a_thickness) + tuple(getattr(self.law, name) for name in self.law._cls.vars)

    def forces(self, body_a, body_b, record_a, record_b):
        """The contact forces [N] of the last detection at the current velocities, into
        both bodies' forces and the records (``apply`` without its detection)."""
        to_b, to_a = self._pair.to_b, self._pair.to_a
        for side, rec_q, rec_t in ((to_b, record_b, record_a), (to_a, record_a, record_b)):
            if side.num_queries:
                q, t = side.query_body, side.tri_body
                wp.launch(surface_kernels.surface_forces, dim=side.num_queries, device=q.device,
                          inputs=[side.hits, side.side, side.queries, q.positions, q.velocities, t.velocities,
                                  self.side_law(side)],
                          outputs=[q.forces, t.forces, rec_q, rec_t])

    def slot_count(self, detector) -> int:
        # two slots per surface vertex of either body: its contact, and its crease partner's
        return 2 * (detector.num_b + detector.num_a)

    def assemble(self, op, collision, base, ck, cc):
        """The contacts' Jacobian slots: with the operator's ``exact_contact_hessian``
        the exact Hessian of each contact's energy (``voxcol.kernels.surface_hessian``,
        PSD-projected when ``op.psd``), else the fixed-normal J^T n n^T J."""
        exact = op.exact_contact_hessian
        sides = self._bind(collision.detector, collision.body_a, collision.body_b).sides
        base_alt = base + sum(side.num_queries for side in sides)  # the partners' slots follow the contacts'
        for side in sides:
            if side.num_queries:
                q, t = side.query_body, side.tri_body
                if exact:
                    wp.launch(surface_hessian_kernels.surface_hessians, dim=side.num_queries, device=op.device,
                              inputs=[side.hits, side.side, side.queries, q.positions, t.positions, q.velocities,
                                      t.velocities, self.side_law(side), q.offset, t.offset, base, 1 if op.psd else 0,
                                      base_alt,
                                      ck, cc, op.contact_jac, op.pdiag])
                else:
                    wp.launch(surface_kernels.surface_jacobians, dim=side.num_queries, device=op.device,
                              inputs=[side.hits, side.side, side.queries, q.velocities, t.velocities,
                                      self.side_law(side),
                                      q.offset, t.offset, base, base_alt, ck, cc, op.contact_jac, op.pdiag])
            base += side.num_queries
            base_alt += side.num_queries

    def num_contacts(self, detector) -> int:
        """Surface vertices of either body closer than the thickness to the other
        surface in the last detection (counted on the device, one int read)."""
        if self._pair is None:
            return 0
        count = self._pair.count
        count.zero_()
        for side in self._pair.sides:
            if side.num_queries:
                wp.launch(surface_kernels.count_within, dim=side.num_queries, device=count.device,
                          inputs=[side.hits, self.side_thickness(side), count])
        return int(count.numpy()[0])

    def own_contacts(self, detector, body_a, body_b) -> tuple[np.ndarray, np.ndarray]:
        """(A's vertices, B's vertices) closer than the thickness to the other surface
        in the last detection, as (N,) bool: the vertices in contact by their own
        query (a triangle corner that only takes a share of a reaction is not)."""
        own = [np.zeros(body_a.num_vertices, dtype=bool), np.zeros(body_b.num_vertices, dtype=bool)]
        if self._pair is not None:
            for mask, side, (verts, _, d, _, _) in zip(own[::-1], self._pair.sides, self.hits().values()):
                mask[verts[d < self.side_thickness(side)]] = True
        return own[0], own[1]

    def energy(self, collision) -> float:
        """Penalty energy [J] of the last detection, both directions (float64 sum)."""
        if self._pair is None:
            return 0.0
        total = 0.0
        for side in self._pair.sides:
            if side.num_queries:
                # Every entry is written (the kernel stores, not adds), so the scratch
                # needs no zeroing; called at every line-search trial of a Newton solve.
                out = side.energies
                wp.launch(surface_kernels.surface_energies, dim=side.num_queries,
                          inputs=[side.hits, self.side_law(side), out], device=collision.body_a.device)
                total += float(out.numpy()[: side.num_queries].astype(np.float64).sum())
        return total

    def restored(self) -> None:
        """The bodies were put back to a frame's start (a recomputed frame): the next
        detection restarts the motion baseline instead of counting the jump."""
        self._fresh = True

    def check(self) -> bool:
        """Once per frame: True when the surface vertices moved farther between two
        detections than the margin covers (the margin has been doubled, logged, and
        the frame must be recomputed)."""
        if self._pair is None:
            return False
        moved = self._pair.moved
        largest = moved.numpy().astype(np.float64)
        moved.zero_()
        relative = float(largest.sum())
        if relative <= self.margin:
            return False
        old = self.margin
        while self.margin < relative:
            self.margin *= 2.0
        self.margin_growths += 1
        log.info("surface contact margin %.3g m was passed by a step's motion (%.3g m): grown to %.3g m, "
                 "recomputing the frame", old, relative, self.margin)
        return True

    # -- host views ----------------------------------------------------------------------
    def _hit_arrays(self):
        return [(s.hits.triangle.numpy()[: s.num_queries], s.hits.d.numpy()[: s.num_queries],
                 s.hits.w.numpy()[: s.num_queries], s.hits.n.numpy()[: s.num_queries]) for s in self._pair.sides]

    def hits(self) -> dict:
        """{"b_on_a", "a_on_b": (query vertex ids (body numbering), triangle ids,
        signed distances d [m], weights (K, 3), normals (K, 3))} of the last detection,
        rows with a triangle within the band only."""
        out = {}
        for key, side, h in zip(("b_on_a", "a_on_b"), self._pair.sides, self._hit_arrays()):
            tri, dist, w, n = h
            keep = tri >= 0
            verts = side.query_body.surface_vertices_np[: side.num_queries]
            out[key] = (verts[keep].astype(np.int64), tri[keep].astype(np.int64), dist[keep].astype(np.float64),
                        w[keep].astype(np.float64), n[keep].astype(np.float64))
        return out
