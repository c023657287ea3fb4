"""Per-frame measurements of a run: contacts, penetration, forces, volume, displacement,
inverted cells.

Penetration is judged independently of the voxel grid and of the contact rule: a
vertex of one body is inside the other when that body's closed outer surface winds
around it (generalised winding number, ``wp.Mesh``), and its depth is its distance to
that surface; both directions are measured (``PairProbe``). The contact gap is the
exact distance from each contacting vertex to the other body's surface, with two
meanings of "contacting" reported side by side:

- carrying contact force (``gap_*``): the vertices the USD shows with contact
  pressure, including triangle corners that take only a barycentric share of another
  vertex's reaction (e.g. tissue draped over an indenter's rim, up to a spacing off
  it);
- found in contact by its own query (``own_gap_*``): the vertex itself is within the
  rule's contact band of the other surface (the surface rule: within the thickness;
  the vertex rules: B's vertices with a partner within the radius, A's none, since
  A's vertices only take reactions there).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .body import Body
from .hexmesh import cell_quality
from .kernels import metrics as metric_kernels


def outer_triangles(body: Body) -> np.ndarray:
    """The triangles of the body's outer surface (a shell's cavity wall left out)."""
    tris = body.surface_triangles_np
    inner = body.vertex_sets.get("inner")
    if inner is None or len(inner) == 0:
        return tris
    on_inner = np.zeros(body.num_vertices, dtype=bool)
    on_inner[inner] = True
    return tris[~np.all(on_inner[tris], axis=1)]


def vertex_areas(points: np.ndarray, triangles: np.ndarray, n: int) -> np.ndarray:
    """Surface area [m^2] that each vertex carries: a third of each adjacent triangle."""
    p = points[triangles]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return np.bincount(triangles.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)


class PenetrationProbe:
    """B's surface vertices against A's closed outer surface: inside by winding number
    (depth = distance to the surface) and, for the vertices that carry contact force,
    their distance to the surface (the contact gap).

    The distance is the exact point-triangle distance to the closest of A's outer
    triangles (``wp.Mesh`` closest-point query), unsigned: a contacting vertex inside A
    counts its depth.
    """

    def __init__(self, body_a: Body, body_b: Body):
        self.body_a, self.body_b = body_a, body_b
        self._triangles = wp.array(outer_triangles(body_a).astype(np.int32).ravel(), dtype=wp.int32,
                                   device=body_a.device)
        self.mesh = None
        self._mesh_of()
        self.indices = body_b.surface_vertices
        n = self.indices.shape[0]
        self.depth = wp.zeros(n, dtype=float, device=body_b.device)  # [m] per B surface vertex, 0 outside
        self.gap = wp.zeros(n, dtype=float, device=body_b.device)  # [m] per B surface vertex, -1 without force
        self._no_force = None
        self._other_gap = None
        lo, hi = body_a.bounds()
        self.max_distance = float(4.0 * np.linalg.norm(hi - lo) + 1.0)

    def _mesh_of(self) -> wp.Mesh:
        """The wp.Mesh over A's current positions array: rebuilt when A joined a model
        (a simulator) after this probe was made, since its positions became a view."""
        if self.mesh is None or self.mesh.points.ptr != self.body_a.positions.ptr:
            self.mesh = wp.Mesh(points=self.body_a.positions, indices=self._triangles, support_winding_number=True)
        return self.mesh

    def probe(self, forces_b=None) -> tuple[np.ndarray, np.ndarray]:
        """(depths (S,) [m], gaps (K,) [m]): the depth of each of B's S surface vertices
        inside A (0 outside), and the distance to A's surface of the K of them whose
        ``forces_b`` (a (N,) vec3 array over all of B's vertices [N]) is nonzero (none
        when ``forces_b`` is None)."""
        if forces_b is None:
            if self._no_force is None:
                self._no_force = wp.zeros(self.body_b.num_vertices, dtype=wp.vec3, device=self.body_b.device)
            forces_b = self._no_force
        self._mesh_of().refit()
        wp.launch(metric_kernels.surface_probe, dim=self.indices.shape[0],
                  inputs=[self.mesh.id, self.indices, self.body_b.positions, forces_b, self.max_distance],
                  outputs=[self.depth, self.gap], device=self.body_b.device)
        g = self.gap.numpy()
        return self.depth.numpy(), g[g >= 0.0].astype(np.float64)

    def probe_two(self, forces_b, other_b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depths, gaps, other gaps): ``probe(forces_b)`` and ``probe(other_b)[1]`` from
        one query pass (the same values: the query and its tests are those of
        ``probe``; the winding-number query is most of a frame's metrics)."""
        if self._other_gap is None:
            self._other_gap = wp.zeros_like(self.gap)
        self._mesh_of().refit()
        wp.launch(metric_kernels.surface_probe_two, dim=self.indices.shape[0],
                  inputs=[self.mesh.id, self.indices, self.body_b.positions, forces_b, other_b, self.max_distance],
                  outputs=[self.depth, self.gap, self._other_gap], device=self.body_b.device)
        g, h = self.gap.numpy(), self._other_gap.numpy()
        return self.depth.numpy(), g[g >= 0.0].astype(np.float64), h[h >= 0.0].astype(np.float64)

    def measure(self) -> tuple[int, float, float]:
        """(vertices inside, their fraction of B's surface, deepest [m])."""
        return _inside(self.probe()[0])


def _inside(d: np.ndarray) -> tuple[int, float, float]:
    inside = int(np.count_nonzero(d > 0.0))
    return inside, inside / max(1, len(d)), float(d.max()) if len(d) else 0.0


def _probe_both(probe: "PenetrationProbe", forces, own):
    """(depths, gaps where ``forces`` is nonzero, gaps over the ``own`` vertices) of one
    body: both selections from one query where both are asked (``probe_two``)."""
    if own is None:
        return (*probe.probe(forces), _NONE)
    own_forces = _as_forces(own, probe.body_b)
    if forces is None:
        return (*probe.probe(forces), probe.probe(own_forces)[1])
    return probe.probe_two(forces, own_forces)


class PairProbe:
    """Both directions of one collision pair, once a frame: B's vertices inside A, A's
    inside B, and the contact gap of the vertices of either body that carry contact
    force. ``measure`` returns the metric columns (see ``COLUMNS``)."""

    COLUMNS = ("inside", "inside_fraction", "max_penetration_m", "a_inside", "a_inside_fraction",
               "a_max_penetration_m", "contacting_vertices", "gap_median_m", "gap_p95_m", "b_gap_median_m",
               "b_gap_p95_m", "a_gap_median_m", "a_gap_p95_m", "own_contacting_vertices", "own_gap_median_m",
               "own_gap_p95_m", "b_own_gap_median_m", "b_own_gap_p95_m", "a_own_gap_median_m", "a_own_gap_p95_m")

    def __init__(self, body_a: Body, body_b: Body):
        self.b_in_a = PenetrationProbe(body_a, body_b)
        self.a_in_b = PenetrationProbe(body_b, body_a)
        # every measure's gaps [m] per body, for run_gaps (the pooled sets are their unions)
        self._run_gaps = {key: [] for key in ("b_", "a_", "b_own_", "a_own_")}

    def measure(self, force_a=None, force_b=None, own_a=None, own_b=None) -> dict:
        """{column: value} at the current positions. force_a, force_b: (N,) vec3 contact
        forces [N] on all of A's and B's vertices (e.g. ``Collision.contact_force_a``);
        a surface vertex is contacting when its force is nonzero. The gap [m] of both
        bodies' contacting vertices pooled, then of B's and of A's alone (``b_gap_*``,
        ``a_gap_*``); without contacting vertices a gap is NaN ("no contact").
        own_a, own_b: (N,) bool over A's and B's vertices, those whose own query found
        contact (``Collision.own_contacts``): the ``own_*`` columns, the same figures
        over those vertices (NaN and 0 when not given)."""
        depth_b, gaps_b, own_b_gaps = _probe_both(self.b_in_a, force_b, own_b)
        depth_a, gaps_a, own_a_gaps = _probe_both(self.a_in_b, force_a, own_a)
        gaps = np.concatenate([gaps_b, gaps_a])
        values = (*_inside(depth_b), *_inside(depth_a), len(gaps), *_spread(gaps), *_spread(gaps_b), *_spread(gaps_a))
        own = np.concatenate([own_b_gaps, own_a_gaps])
        values += (len(own), *_spread(own), *_spread(own_b_gaps), *_spread(own_a_gaps))
        for key, g in zip(("b_", "a_", "b_own_", "a_own_"), (gaps_b, gaps_a, own_b_gaps, own_a_gaps)):
            self._run_gaps[key].append(g)
        return dict(zip(self.COLUMNS, values))

    def run_gaps(self) -> dict:
        """{column prefix ("", "b_", "a_", "own_", "b_own_", "a_own_"): (median, 95th
        percentile) [m]} of the gaps of every ``measure`` so far pooled (each frame's
        contacting vertices, all frames together: the run's distribution of the contact
        gap; "" and "own_" both bodies'), NaN without any."""
        pooled = {key: np.concatenate(parts) if parts else _NONE for key, parts in self._run_gaps.items()}
        pooled[""] = np.concatenate([pooled["b_"], pooled["a_"]])
        pooled["own_"] = np.concatenate([pooled["b_own_"], pooled["a_own_"]])
        return {key: _spread(g) for key, g in pooled.items()}


_NONE = np.zeros(0)


def _as_forces(mask: np.ndarray, body: Body) -> wp.array:
    """A (N,) vec3 array, nonzero where ``mask`` is: what ``PenetrationProbe.probe``
    selects its gap vertices by."""
    f = np.zeros((body.num_vertices, 3), dtype=np.float32)
    f[np.asarray(mask, dtype=bool), 0] = 1.0
    return wp.array(f, dtype=wp.vec3, device=body.device)


def _spread(gaps: np.ndarray) -> tuple[float, float]:
    """(median, 95th percentile) [m], NaN for none."""
    if len(gaps) == 0:
        return math.nan, math.nan
    return float(np.median(gaps)), float(np.percentile(gaps, 95.0))


def max_displacement(body: Body, positions: np.ndarray | None = None) -> float:
    """Largest |x - x_rest| [m] over the body (``positions``: its current ones read
    already, (N, 3) [m]; on CUDA each read is a copy and a sync)."""
    u = (body.positions.numpy() if positions is None else positions) - body.rest_positions.numpy()
    return float(np.sqrt((u * u).sum(axis=1).max()))


def inverted_cells(body: Body, positions: np.ndarray | None = None) -> int | None:
    """Cells with a corner Jacobian or a Kuhn tetrahedron <= 0 at the body's current
    positions (``cell_quality``, the builder's test of its rest cells): a lattice
    tangled there, whose figures nearby mean nothing. None for a body built without
    its cell list (``cells_np``). ``positions``: as ``max_displacement``'s."""
    cells = getattr(body, "cells_np", None)
    if cells is None:
        return None
    x = body.positions.numpy() if positions is None else positions
    return int((cell_quality(x.astype(np.float64), cells, 1.0) <= 0.0).sum())


class ContactForceMeter:
    """Frame-averaged total contact force [N] on body A of a collision.

    A penalty contact rings at its own high frequency, so the force of one substep
    says little; this observer (``Simulator.observers``: sampled after the contacts
    each substep) sums the force on A over the frame's substeps, and ``mean()``
    returns it averaged. An implicit integrator samples it after each step, at the
    end state, because backward Euler applies the end-of-step force over the step
    (the explicit step applies the start-of-step force, where its forces are found).
    """

    def __init__(self, collision):
        self.collision = collision
        self.total = wp.zeros(1, dtype=wp.vec3, device=collision.body_a.device)
        self.substeps = 0

    def sample(self):
        f = self.collision.contact_force_a
        wp.launch(metric_kernels.accumulate_sum, dim=f.shape[0], inputs=[f], outputs=[self.total], device=f.device)
        self.substeps += 1

    def mean(self) -> np.ndarray:
        """Mean force on A [N] since the last call, and reset."""
        m = self.total.numpy()[0].astype(np.float64) / max(1, self.substeps)
        self.total.zero_()
        self.substeps = 0
        return m
