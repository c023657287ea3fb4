"""Hexahedral lattices from the user's closed surfaces (``voxcol.mesh_input.Surface``).

``body_from_surface`` covers the surface's box with cubic cells of the given spacing h.
The *core* is the cells whose eight corners the surface's generalised winding number
(``wp.Mesh``, robust to small holes and scan noise) puts inside, at least ``DEEP`` h
deep, and in thin parts (no grid vertex within ``THIN_REACH`` cells deeper than
``THIN_BELOW`` h: the bunny's ears) also the cells whose centre lies ``THIN_CENTRE`` h
deep, their shallower corners moved in to ``DEEP`` h (``_thin_corners_in``, as far as the
cell-quality guard lets them; a 2 h sheet holds too few all-corners-deep cells, and those
meet by edges); it is made manifold at
every vertex and kept to its largest face-connected piece. A *pillow* then joins it to the surface: every outer face of the core is
extruded to the surface, each core corner to its closest surface point (one new
vertex per corner, so pillow cells share their sides), every pillow cell having
exactly one face on the surface. Where a pillow cell comes out thin (a staircase
riser under a gently sloping surface), the staircase under it is relaxed off the grid
(``_relax_pillow``: outer vertices smoothed along the surface, inner ones put
``PILLOW_DEPTH`` h below them, nearby core vertices relaxed), so that the pillow
spans two roughly parallel surfaces. Where the core is one cell thin and a core
vertex's pillow cells lie on both sides of the sheet, those on the side its surface
point is not on get a second outer vertex there (``_split_two_sided``). Where a rim or a fillet turns within a cell or two,
the outer vertices whose faces cut a chord across it get their surface point
re-chosen (``_fit_rims``: closest point, the hit along the core's normal, or the
point between their neighbours, by cell quality and then chord); then the outer
vertices nearest to the surface's creases (``feature_lines``: edges bent by more than
``CREASE_ANGLE``, chained) are snapped onto them (``_fit_creases``); the rim fit runs again
with the snapped vertices held (those whose chords are still beyond 0.15 h excepted) and slides along the surface towards each neighbour among
its candidates (``RIM_SLIDES``), which spread the outer vertices along a fillet's arc or
towards a crease where one chord spanned it; a face still beyond 0.15 h has a corner moved
towards the rim with its inner vertex, so the pillow cell shears instead of folding
(``_fit_rims_paired``); and an outer face whose default diagonal cuts
a chord across a crease or a fillet is split along its other one (``_choose_diagonals``). Quality
(``cell_quality``: smallest corner Jacobian
or Kuhn tetrahedron against a cube's): a pillow cell at most ``ERODE_BELOW`` within
``POCKET_REACH`` cells of a pocket has the core cell under it taken out and the pillow rebuilt (``EROSION_ROUNDS``); what is still
below ``quality`` has its outer corners pulled back halfway, repeatedly, unless it is
folded with them on the surface (away from a pocket: pulling back cannot unfold it and
only spreads slivers round it); a pillow cell still below ``KEEP_ABOVE`` (folded, or a
light stiff sliver) is left out and counted.

Why the boundary moved onto the surface, not the surface embedded in the cells with
trilinear weights: the contact rule and the penetration probe act on the lattice's own
surface, so only a lattice whose surface is the real one touches where the real one
does (an embedded surface would leave the staircase, up to sqrt(3)/2 h away, as what
the other body meets). Why a pillow, not the staircase's own boundary vertices moved:
on a sphere of radius 30 mm at 4 mm, moving them flattened the cells with two faces on
the boundary (224 of 552 came out below a fifth of a cube, and the guard pulled back
476 of the 482 moved vertices, Hausdorff 0.42 h); the pillow needs no pull-back there
(Hausdorff 0.054 h). The imported surface itself is still embedded, for the USD only
(``ImportedSurface``).

Tissue gets layers by depth below the outer surface (each cell by its centre's
distance to it), vertex sets by region (half-spaces, boxes), and a pocket cut by
another body's shape; an implant can be solid or a closed shell with a cavity (the
inflation driver's), ``shell_layers`` cells thick below the surface.

Every body built here carries ``body.mesh_report`` (``MeshReport``): its volume
against the surface's own, the two-way Hausdorff distance between its outer surface
and the input, the smallest cell volume against the median, inverted cells.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from . import _checks
from .body import Body, signed_volume
from .hexmesh import HEX_FACES, cell_quality, hex_volumes
from .lattice import _build, _check_common, _check_material, _grid_cells
from .materials import DEFAULT_NEIGHBOURHOOD, Material
from .mesh_input import MeshError, Surface

__all__ = ["body_from_surface", "body_from_arrays", "MeshReport", "ImportedSurface", "SurfaceQuery",
           "Region", "thinnest_part", "feature_lines"]

OUTSIDE, KEPT, CAVITY, POCKET = 0, 1, 2, 3
EROSION_ROUNDS = 4  # only next to a pocket (where its wall meets the surface); since _relax_pillow, erosion
# elsewhere only ate the bunny's ears (12.0 h Hausdorff, -1.04 %, 117 s; without: 4.95 h, -0.65 %, 55 s)
KEEP_ABOVE = 0.02  # pillow cells of a lower quality at the end are left out
POCKET_REACH = 2  # [cells] erosion takes core cells within this many of the pocket (1: 153 tissue cells left out in planning_teardrop, 2: 111)
ERODE_BELOW = 1e-3  # pillow cell quality under which the core cell beneath goes (more eroded the teardrop into folding)
DEEP = 0.2  # [h] the core's corners lie at least this deep: the pillow's thinnest before _relax_pillow (0.35 lost
# more of the bunny's ears, whose tips are 2.4 h thick at 2.5 mm; 0.1 no better there)
SHELL_EXTRA = 0.85  # [h] a shell keeps the cells whose centre lies less than (n + this) h deep
CHORD_REFIT = 0.1  # [h] outer vertices with a chord farther than this off the surface get their point re-chosen
QUALITY_ENOUGH = 0.05  # pillow cell quality above which the re-choice looks only at the chords
TRIANGLE_FLOOR = 0.1  # (triangle_quality) the re-choice keeps outer triangles above this, or as they were
RIM_SWEEPS = 4
RIM_SLIDES = (0.125, 0.25, 0.5)  # after the crease fit, the rim fit again with these slides: each vertex also
# tries the surface point nearest to the point this fraction of the way to each neighbour. Empty: no second
# pass. Measured (teardrop08_4 / cylinder 4 mm / 3 mm / mound5, Hausdorff [h]): none 0.407 / 0.550 / 0.665 / 0.151;
# (0.5,) 0.168 / - / - / 0.137; (0.1, 0.2, 0.4) 0.126 / 0.081 / 0.422 / 0.126; these 0.111 / 0.077 / 0.455 / 0.108.
# Slides in the first rim fit instead (before the crease fit) took the box at 3 mm 0.244 -> 0.315 h and the
# mound's smallest cell 0.191 -> 0.156 of the median; after it, with the snapped vertices held, neither changes
AGAIN_RINGS = 2
CREASES_AGAIN = 1  # then the crease fit again, and the sliding pass within AGAIN_RINGS edges of what it snapped
# (box at 4 mm: 0.757 -> 0.000 h, at 3 mm 0.244 -> 0.132 h, the faceted sphere 0.144 -> 0.127 h; a second time
# changed none of the crease shapes; the second sliding pass over every vertex gave the same figures there)
SLIDE_SWEEPS = 8  # sweeps of the sliding pass (4: the cylinder at 4 mm 0.107 h; 12: as 8)
SLIDE_HOLD_BELOW = 0.05  # the sliding pass leaves the outer vertices of pillow cells below this quality as they
# are (what the quality guard pulls back and leaves out): with all of them free the bunny at 2.5 mm left 130 cells
# out instead of 117, its smallest 0.074 of the median instead of 0.082
PAIRED_SWEEPS = 4  # sweeps of _fit_rims_paired (0: off)
PAIRED_STEPS = (1.0, 0.5, 0.25, 0.125)  # an outer vertex tries these fractions of its step to the rim point
PAIRED_SHARES = (1.0, 0.5, 0.0)  # the inner vertex moves this share of its outer vertex's step
CREASE_ANGLE = 18.0  # [deg] an edge is a crease where its triangles' normals differ by more: a face diagonal
# (sqrt(2) h) across a crease of this angle sags 0.11 h, past CHORD_REFIT. The smooth references' edges reach
# 2.9 deg (icospheres), 8.5 (teardrop), 14.1 (the mound's fillet facets); Warp's faceted sphere's 18.8-22.8
CREASE_TRIANGLE_FLOOR = 0.25  # (triangle_quality) a crease snap keeps a split of each of its outer faces above
# this, or as it was: with TRIANGLE_FLOOR (0.1) ball_press's largest skin stretch went 1.36 -> 2.43 (its smallest
# surface triangle 0.249 -> 0.088)
CORNER_TURN = 45.0  # [deg] a crease chain turning by more breaks there (a corner its nearest vertex is snapped onto)
CREASE_MIN_LENGTH = 1.0  # [h] chains shorter than this are left out (scan noise: a triangle's edge or two)
CREASE_REACH = 1.25  # [h] a crease sample takes the outer vertex nearest to it within this: the outer vertices
# are closest points of core corners, which never lie on a convex crease, so the nearest can be a cell off it
# (a box's at 4 mm, Hausdorff 0.89 / 1.04 / 0.76 h with 0.75 / 1.0 / 1.25 h; the faceted sphere 0.165 h with each)
CORNER_REACH = 1.75  # [h] a crease corner takes the nearest outer vertex within this whose move the guard passes
# (within 0.75 h 19 of the faceted sphere's 80 corners had none)
RELAX_BELOW = 0.2  # pillow cell quality under which its vertices (and RELAX_RINGS rings round them) are relaxed
RELAX_RINGS = 2
RELAX_ROUNDS = 8  # tangential smoothing rounds of the outer vertices on the surface
PILLOW_DEPTH = 0.75  # [h] the relaxed inner vertices lie this far below their outer vertex's surface point
CORE_RINGS = 2  # core vertices this many edges from a moved inner vertex are relaxed (Jacobi)
CORE_ROUNDS = 4
RELAX_FLOOR = 0.05  # no relaxed cell (core or pillow) is left below this quality (or below what it was)
# [h] a relaxed outer vertex whose guard left it further than this off the surface (on a chord
# between two surface points) is put back on it (_guard_on_surface). 0.15: the issue's Hausdorff
# bar; 0 would also move the bunny's ~18000 vertices within a few hundredths of h of it (and
# every other body with them): moved together (not one at a time) that left 98 of its cells out
# at 2.5 mm (90 before) and body->mesh at 1.716 h (1.645): a vertex moved onto the surface
# lengthened a chord across a rim beside it
ON_SURFACE_TOL = 0.15
THIN_BELOW = 1.9  # [h] a thin part: no grid vertex within THIN_REACH cells lies deeper than this (the bunny's
# mesh->body at 2.5 / 2 mm: 1.25 h 3.4 h / -, 1.6 h 2.0 h / -, 1.8 h 1.57 / 2.36 h, 1.9 h 1.14 / 1.40 h; 2.0 h also
# took in the hollow ball's 4-cell wall at 2 mm (smallest cell 0.259 -> 0.239 of the median), 2.5 h the teardrop's rim)
THIN_REACH = 2  # [cells]
THIN_CENTRE = 0.3  # [h] in a thin part a cell whose centre lies this deep joins the core, its shallow corners
# moved in (0: corners up to 0.8 h out, squashed to a median quality of 0.10 and mostly backed off; with THIN_BELOW
# at 1.6 h the bunny's mesh->body at 2.5 mm was 1.77, 2.03 and 1.84 h for 0.2, 0.3 and 0.4 h: not tuned further)
SPLIT_TWO_SIDED = True  # per-side pillow corners where the core is one cell thin (_split_two_sided); False for
# comparison (the bunny at 2.5 mm: 90 pillow cells left out instead of 114, mesh->body 1.015 h instead of 1.389 h)
_HEX_EDGES = np.array([(c, c | (1 << a)) for c in range(8) for a in range(3) if not (c >> a) & 1])


class SurfaceQuery:
    """A ``wp.Mesh`` of a surface, built about its box centre (float32 keeps its
    precision there, wherever the surface lies), answering in float64 scene metres."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, device=None, winding: bool = True):
        import warp as wp

        self.device = wp.get_device(device)
        self.reference = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self._points = wp.array((self.vertices - self.reference).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.mesh = wp.Mesh(points=self._points,
                            indices=wp.array(self.triangles.astype(np.int32).ravel(), dtype=wp.int32, device=self.device),
                            support_winding_number=winding)
        self.winding = winding

    def query(self, points: np.ndarray, max_distance: float = 1.0e6, signed: bool = True):
        """(closest (N, 3) [m], face (N,), bary (N, 2), inside (N,) bool or None; None
        also with ``signed=False``, which skips the winding number, the costly part)."""
        import warp as wp

        from .kernels import mesh_query as mq

        n = len(points)
        d = self.device
        x = wp.array((np.asarray(points, dtype=np.float64) - self.reference).astype(np.float32), dtype=wp.vec3, device=d)
        closest = wp.empty(n, dtype=wp.vec3, device=d)
        face = wp.empty(n, dtype=wp.int32, device=d)
        bary = wp.empty(n, dtype=wp.vec2, device=d)
        inside = None
        if n == 0:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=bool)
        if self.winding and signed:
            inside_dev = wp.empty(n, dtype=wp.int32, device=d)
            wp.launch(mq.closest_and_winding, dim=n, inputs=[self.mesh.id, x, float(max_distance)],
                      outputs=[closest, face, bary, inside_dev], device=d)
            inside = inside_dev.numpy().astype(bool)
        else:
            wp.launch(mq.closest_unsigned, dim=n, inputs=[self.mesh.id, x, float(max_distance)],
                      outputs=[closest, face, bary], device=d)
        return (closest.numpy().astype(np.float64) + self.reference, face.numpy().astype(np.int64),
                bary.numpy().astype(np.float64), inside)

    def normals(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Unit outward normals (N, 3) at surface points given by face and barycentric
        (u, v) (``query``'s): the blend of the corners' area-weighted normals, smooth
        across the triangles (a scan's own facets are noisy)."""
        if not hasattr(self, "_vertex_normals"):
            p = self.vertices[self.triangles]
            area_normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
            vn = np.zeros_like(self.vertices)
            for c in range(3):
                np.add.at(vn, self.triangles[:, c], area_normal)
            self._vertex_normals = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        f = np.maximum(face, 0)
        vn = self._vertex_normals[self.triangles[f]]  # (N, 3 corners, 3)
        w = np.stack([bary[:, 0], bary[:, 1], 1.0 - bary[:, 0] - bary[:, 1]], axis=1)  # wp.mesh_eval_position's
        n = np.einsum("nc,nci->ni", w, vn)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance [m] of each point to the surface."""
        closest, _, _, _ = self.query(points)
        return np.linalg.norm(np.asarray(points, dtype=np.float64) - closest, axis=1)

    def rays(self, origins: np.ndarray, directions: np.ndarray, max_distance: float) -> np.ndarray:
        """Distance [m] along each ray to the first hit (``max_distance`` if none)."""
        import warp as wp

        from .kernels import mesh_query as mq

        d = self.device
        out = wp.empty(len(origins), dtype=float, device=d)
        wp.launch(mq.ray_hit_distance, dim=len(origins),
                  inputs=[self.mesh.id, wp.array((origins - self.reference).astype(np.float32), dtype=wp.vec3, device=d),
                          wp.array(directions.astype(np.float32), dtype=wp.vec3, device=d), float(max_distance)],
                  outputs=[out], device=d)
        # A miss reads max_distance exactly: the kernel's float32 copy of it can lie below the float64 one
        # (3 h at 2.5 mm: 0.0075 -> 0.00749999983), and a caller's ``t < max_distance`` then took a miss for
        # a hit at max_distance (the bunny's outer vertices 1.7 h inside its ears at 2.5 mm)
        t = out.numpy().astype(np.float64)
        return np.where(t >= np.float32(max_distance), float(max_distance), t)


def thinnest_part(surface: Surface, query: SurfaceQuery | None = None) -> float:
    """The body's thinnest part [m]: the 1st percentile over its triangles of the
    distance from the centroid inward along the normal to the far side (a percentile,
    not the minimum, so that a ray grazing a crease or a scan spike does not decide)."""
    query = query or SurfaceQuery(surface.vertices, surface.triangles, winding=False)
    p = surface.vertices[surface.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 0.0
    n = n[ok] / norm[ok, None]
    c = p[ok].mean(axis=1)
    reach = float(np.linalg.norm(surface.extent))
    eps = 1.0e-6 * reach
    dist = query.rays(c - eps * n, -n, 2.0 * reach) + eps
    return float(np.percentile(dist, 1.0))


@dataclass
class Region:
    """A vertex set by position: a half-space {x : (x - point) . normal >= 0} or a box."""

    kind: str  # "half_space" or "box"
    a: tuple  # point [m] or box lower corner [m]
    b: tuple  # normal [-] or box upper corner [m]

    def contains(self, x: np.ndarray) -> np.ndarray:
        a, b = np.asarray(self.a, dtype=np.float64), np.asarray(self.b, dtype=np.float64)
        if self.kind == "half_space":
            return (x - a) @ b >= 0.0
        return np.all((x >= a) & (x <= b), axis=1)


@dataclass
class MeshReport:
    """What a body from a surface measured when it was built (lengths [m], volumes [m^3])."""

    source: str
    spacing: float
    cells: int
    volume_mesh: float  # the input surface's, divergence theorem
    volume_lattice: float  # the cells' own, plus the cavity of a shell
    hausdorff_body_to_mesh: float  # largest distance of the body's outer surface to the input's (sampled)
    hausdorff_mesh_to_body: float  # and of the input's to the body's
    min_cell_volume: float
    median_cell_volume: float
    inverted_cells: int  # cells with a non-positive hexahedral or Kuhn volume
    vertices_moved: int  # outer vertices moved onto the surface
    vertices_held_back: int  # of them, pulled back (not all the way) by the quality guard
    thinnest: float  # thinnest_part of the input
    cells_dropped: int = 0  # in pieces not connected to the largest by faces
    cells_eroded: int = 0  # core cells taken out under pillow cells that came out bad
    pillow_cells_removed: int = 0  # pillow cells still folded at the end, left out
    outer_vertices_split: int = 0  # second outer vertices where the core is one cell thin (_split_two_sided)
    pocket_cells: int = 0
    hausdorff_at: tuple | None = None  # (x, y, z) [m], world (build_world adds the origin): where the larger distance is
    notes: list = field(default_factory=list)

    @property
    def volume_error(self) -> float:
        """(lattice - mesh) / mesh [-]."""
        return (self.volume_lattice - self.volume_mesh) / self.volume_mesh

    @property
    def hausdorff(self) -> float:
        return max(self.hausdorff_body_to_mesh, self.hausdorff_mesh_to_body)

    def line(self) -> str:
        """One line for the run summary."""
        return (f"{self.cells} cells at {self.spacing * 1e3:.3g} mm; volume {self.volume_lattice * 1e6:.2f} ml vs mesh "
                f"{self.volume_mesh * 1e6:.2f} ml ({self.volume_error:+.2%}); Hausdorff {self.hausdorff * 1e3:.3f} mm "
                f"({self.hausdorff / self.spacing:.3f} h)"
                + ("" if self.hausdorff_at is None else
                   " at ({:.1f}, {:.1f}, {:.1f}) mm".format(*(round(1e3 * c, 1) + 0.0 for c in self.hausdorff_at)))
                + f"; smallest cell {self.min_cell_volume / self.median_cell_volume:.3f}"
                f" of the median; {self.inverted_cells} inverted"
                + (f"; {self.pillow_cells_removed} folded or sliver surface cells left out" if self.pillow_cells_removed else ""))


class ImportedSurface:
    """The user's own surface embedded in a body's cells, for the USD.

    Each imported vertex follows the cell holding it by trilinear weights (its corners
    ``cell_corners`` (V, 8), body numbering; ``weights`` (V, 8)); its contact pressure
    is the barycentric blend of the lattice surface triangle closest to it
    (``pressure_vertices`` (V, 3), ``pressure_weights`` (V, 3)), since the pressure
    lives on the lattice's surface vertices only (trilinear weights would mix in the
    cell's inner corners, which carry none). A vertex more than half a cell outside the
    cell holding it (over a pocket, or a thin part's rim the lattice cut off) follows the
    trilinear point its clipped parameters reach at their rest offset ``rest_offsets``
    (V, 3) [m] (zero elsewhere): a translation, not an extrapolation that would multiply
    the cell's deformation, and at rest the input's own point. ``fit_distance`` (V,) [m]: each imported
    vertex's distance at rest from the lattice's outer surface, the one the contact acts
    on: where it is large (a thin part's rim, the pocket) the imported surface shows a
    shape the simulation did not have.
    """

    def __init__(self, vertices, triangles, cell_corners, weights, pressure_vertices, pressure_weights, source,
                 fit_distance=None, rest_offsets=None):
        self.rest = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int32)
        self.cell_corners = cell_corners
        self.weights = weights
        self.pressure_vertices = pressure_vertices
        self.pressure_weights = pressure_weights
        self.source = source
        self.fit_distance = None if fit_distance is None else np.asarray(fit_distance, dtype=np.float64)
        self.rest_offsets = np.zeros((len(self.rest), 3)) if rest_offsets is None else np.asarray(rest_offsets, np.float64)
        self._offset_rows = np.flatnonzero(np.any(self.rest_offsets != 0.0, axis=1))

    def positions(self, body_positions: np.ndarray) -> np.ndarray:
        """Imported vertex positions (V, 3) [m] from all body vertex positions (N, 3)."""
        x = np.asarray(body_positions, dtype=np.float64)
        p = np.einsum("vc,vci->vi", self.weights, x[self.cell_corners])
        p[self._offset_rows] += self.rest_offsets[self._offset_rows]
        return p

    def pressure(self, body_pressure: np.ndarray) -> np.ndarray:
        """Contact pressure (V,) [Pa] from the body's per-vertex pressure (N,)."""
        p = np.asarray(body_pressure, dtype=np.float64)
        return (self.pressure_weights * p[self.pressure_vertices]).sum(axis=1)


# -- geometry helpers ----------------------------------------------------------------
def triangle_quality(p: np.ndarray) -> np.ndarray:
    """Per triangle (T, 3, 3): 4 sqrt(3) area / (sum of squared edges), 1 equilateral, 0 flat."""
    e2 = sum(((p[:, (i + 1) % 3] - p[:, i]) ** 2).sum(axis=1) for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return 4.0 * np.sqrt(3.0) * area / np.maximum(e2, 1e-300)


def _trilinear(ref: np.ndarray, corners: np.ndarray, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Weights (V, 8) with sum_c w_c corners[:, c] = ref, by Newton on the trilinear map
    (parameters kept in [-0.5, 1.5]: a point just outside its cell extrapolates), and
    what is left, ref - sum_c w_c corners[:, c] (V, 3) [m]: zero where Newton reached
    the point, a point's offset from its cell's reach where the clip held it back."""
    xi = np.full((len(ref), 3), 0.5)
    bits = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)], dtype=np.float64)  # (8, 3)

    def shape(xi):
        f = bits[None] * xi[:, None, :] + (1 - bits[None]) * (1 - xi[:, None, :])  # (V, 8, 3)
        return f, f.prod(axis=2)

    for _ in range(iterations):
        f, w = shape(xi)
        r = np.einsum("vc,vci->vi", w, corners) - ref
        jac = np.empty((len(ref), 3, 3))
        for a in range(3):
            df = f.copy()
            df[:, :, a] = 2 * bits[None, :, a] - 1
            jac[:, :, a] = np.einsum("vc,vci->vi", df.prod(axis=2), corners)
        xi = np.clip(xi - np.linalg.solve(jac, r[..., None])[..., 0], -0.5, 1.5)
    f, w = shape(xi)
    return w, ref - np.einsum("vc,vci->vi", w, corners)


def _sample_triangles(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The corners, edge midpoints and centroids of the triangles (where a Hausdorff
    distance between two triangulations is sampled)."""
    p = vertices[triangles]
    return np.concatenate([vertices[np.unique(triangles)], 0.5 * (p[:, 0] + p[:, 1]), 0.5 * (p[:, 1] + p[:, 2]),
                           0.5 * (p[:, 2] + p[:, 0]), p.mean(axis=1)])


def _grid_depths(q_in: SurfaceQuery, grid: np.ndarray, shape: tuple[int, int, int], h: float) -> np.ndarray:
    """Signed distance [m] (+ inside, by the winding number) of each grid vertex to the surface.

    The winding number (the costly query: 27 of the bunny's 74 s when asked at every
    vertex) is asked only within 2 h of the surface and at every second vertex along
    each axis; a vertex farther than 2 h takes the sign of the coarse vertex below it
    (at most sqrt(3) h away, so the segment between them cannot reach the surface)."""
    ni, nj, nk = shape
    closest, _, _, _ = q_in.query(grid, signed=False)
    dist = np.linalg.norm(grid - closest, axis=1)
    k, j, i = np.meshgrid(np.arange(nk + 1), np.arange(nj + 1), np.arange(ni + 1), indexing="ij")
    k, j, i = k.ravel(), j.ravel(), i.ravel()
    coarse = (k % 2 == 0) & (j % 2 == 0) & (i % 2 == 0)
    ask = coarse | (dist <= 2.0 * h)
    closest_ask, _, _, inside_ask = q_in.query(grid[ask])
    dist[ask] = np.linalg.norm(grid[ask] - closest_ask, axis=1)
    inside = np.zeros(len(grid), dtype=bool)
    inside[ask] = inside_ask
    far = ~ask
    below = ((k[far] - k[far] % 2) * (nj + 1) + (j[far] - j[far] % 2)) * (ni + 1) + (i[far] - i[far] % 2)
    inside[far] = inside[below]
    return np.where(inside, dist, -dist)


def _touching(mask: np.ndarray, outside: bool) -> np.ndarray:
    """The cells that are in ``mask`` or touch a cell of it by a face, an edge or a
    corner (past the grid counts as in ``mask`` when ``outside``)."""
    nk, nj, ni = mask.shape
    near = np.zeros(mask.shape, dtype=bool)
    padded = np.pad(mask, 1, constant_values=outside)
    for dk in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                near |= padded[1 + dk:1 + dk + nk, 1 + dj:1 + dj + nj, 1 + di:1 + di + ni]
    return near


def _face_components(keep: np.ndarray) -> np.ndarray:
    """Labels (same shape) of the face-connected components of ``keep`` (-1 elsewhere)."""
    big = np.iinfo(np.int64).max
    label = np.where(keep, np.arange(keep.size).reshape(keep.shape), big)
    while True:
        new = label.copy()
        for axis in range(3):
            for shift in (1, -1):
                rolled = np.roll(label, shift, axis=axis)
                edge = [slice(None)] * 3
                edge[axis] = 0 if shift == 1 else -1
                rolled[tuple(edge)] = big  # no wrap-around
                new = np.where(keep, np.minimum(new, rolled), big)
        if np.array_equal(new, label):
            return np.where(keep, label, -1)
        # Pointer jumping: a cell's label is a cell of its own component, whose label is
        # smaller still (the same fixed point, the component's smallest index, in a few
        # rounds instead of one per cell along the component)
        flat = new.reshape(-1)
        for _ in range(4):
            ok = flat != big
            flat = np.where(ok, flat[np.where(ok, flat, 0)], big)
        label = flat.reshape(keep.shape)


def _block_groups(pattern: int, value: int) -> list[list[int]]:
    """Face-connected groups (cells differing in one bit) of the cells of a 2x2x2 block
    whose bit in ``pattern`` equals ``value``."""
    members = [c for c in range(8) if (pattern >> c) & 1 == value]
    groups, seen = [], set()
    for c in members:
        if c in seen:
            continue
        stack, group = [c], []
        seen.add(c)
        while stack:
            a = stack.pop()
            group.append(a)
            for b in (a ^ 1, a ^ 2, a ^ 4):
                if b in members and b not in seen:
                    seen.add(b)
                    stack.append(b)
        groups.append(group)
    return groups


def _manifold_table(add: bool) -> np.ndarray:
    """For each of the 256 patterns of kept cells around a vertex, the pattern with
    cells put in (``add``) or taken out until the kept and the other cells are each
    face-connected (the surface through the vertex is then one disc)."""
    table = np.arange(256, dtype=np.int64)
    for pattern in range(256):
        p = pattern
        while True:
            kept, empty = _block_groups(p, 1), _block_groups(p, 0)
            if len(kept) <= 1 and len(empty) <= 1:
                break
            if add:
                if len(empty) > 1:  # fill all but the largest empty group
                    best = max(empty, key=len)
                    p = 255 & ~sum(1 << c for c in best)
                else:  # join the kept groups through the empty cell touching most of them
                    cand = [c for c in range(8) if not (p >> c) & 1]
                    c = max(cand, key=lambda c: sum((p >> b) & 1 for b in (c ^ 1, c ^ 2, c ^ 4)))
                    p |= 1 << c
            elif len(kept) > 1:
                best = max(kept, key=len)
                p = sum(1 << c for c in best)
            else:  # take out the kept cell touching most of the other cells by a face
                cand = [c for c in range(8) if (p >> c) & 1]
                c = max(cand, key=lambda c: sum(not (p >> b) & 1 for b in (c ^ 1, c ^ 2, c ^ 4)))
                p &= ~(1 << c)
        table[pattern] = p
    return table


_MANIFOLD_ADD = _manifold_table(True)
_MANIFOLD_REMOVE = _manifold_table(False)


def _block_patterns(mask: np.ndarray) -> np.ndarray:
    m = np.pad(mask, 1)
    shape = tuple(s - 1 for s in m.shape)
    pattern = np.zeros(shape, dtype=np.int64)
    for c in range(8):
        di, dj, dk = c & 1, (c >> 1) & 1, (c >> 2) & 1
        pattern |= m[dk:dk + shape[0], dj:dj + shape[1], di:di + shape[2]].astype(np.int64) << c
    return pattern


def _scatter_blocks(bits: np.ndarray) -> np.ndarray:
    shape = tuple(s + 1 for s in bits.shape)
    out = np.zeros(shape, dtype=bool)
    for c in range(8):
        di, dj, dk = c & 1, (c >> 1) & 1, (c >> 2) & 1
        out[dk:dk + bits.shape[0], dj:dj + bits.shape[1], di:di + bits.shape[2]] |= ((bits >> c) & 1) > 0
    return out[1:-1, 1:-1, 1:-1]


_FEWEST_ADDITIONS: dict = {}


def _block_is_manifold(p: int) -> bool:
    return len(_block_groups(p, 1)) <= 1 and len(_block_groups(p, 0)) <= 1


def _smallest_flips(p: int, cells: list[int]) -> list[tuple[int, ...]]:
    """The smallest sets of the block's ``cells`` (bit indices) whose flip (in if out, out
    if in) makes the block pattern ``p`` manifold, in ``itertools.combinations`` order;
    none if no set of them does."""
    for n in range(1, len(cells) + 1):
        sets = [combo for combo in itertools.combinations(cells, n)
                if _block_is_manifold(p ^ sum(1 << c for c in combo))]
        if sets:
            return sets
    return []


def _fewest_additions(pattern: np.ndarray, addable: np.ndarray) -> np.ndarray:
    """Per 2x2x2 block (``_block_patterns``), the cells to put in (bits) that make it
    manifold, fewest first, from those ``addable`` allows; 0 where none does or none is
    needed. The table's one fix (``_MANIFOLD_ADD``) may need a cell that is not
    addable where another one would do."""
    out = np.zeros_like(pattern)
    bad = np.flatnonzero((_MANIFOLD_REMOVE[pattern] != pattern).ravel())
    if len(bad) == 0:
        return out
    flat_p, flat_a = pattern.ravel()[bad], addable.ravel()[bad]
    fixes = np.zeros(len(bad), dtype=np.int64)
    for k, (p, a) in enumerate(zip(flat_p.tolist(), flat_a.tolist())):
        key = (p, a & ~p & 255)
        if key not in _FEWEST_ADDITIONS:
            sets = _smallest_flips(p, [c for c in range(8) if (key[1] >> c) & 1])
            _FEWEST_ADDITIONS[key] = sum(1 << c for c in sets[0]) if sets else 0
        fixes[k] = _FEWEST_ADDITIONS[key]
    out.reshape(-1)[bad] = fixes
    return out


def _keep_deepest(pattern: np.ndarray, out: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The cells to take out per block (bits; ``out`` the table's choice) given each
    cell's ``depth`` (labels' shape [m], its shallowest corner's): where a block's kept
    cells form several groups, the group holding the deepest cell stays (the table keeps
    the largest); then the fewest kept cells go that make the block manifold, the
    shallowest such set (the table takes the one touching most empty cells by a face)."""
    bad = np.argwhere(out != 0)
    if len(bad) == 0:
        return out
    out = out.copy()
    d = np.pad(depth, 1, constant_values=-np.inf)
    for k, j, i in bad:
        p = int(pattern[k, j, i])
        cd = [d[k + ((c >> 2) & 1), j + ((c >> 1) & 1), i + (c & 1)] for c in range(8)]
        groups = _block_groups(p, 1)
        keep = max(groups, key=lambda g: (max(cd[c] for c in g), len(g)))
        q = sum(1 << c for c in keep)
        if not _block_is_manifold(q):
            sets = _smallest_flips(q, [c for c in range(8) if (q >> c) & 1])
            if sets:
                q &= ~sum(1 << c for c in min(sets, key=lambda combo: max(cd[c] for c in combo)))
        out[k, j, i] = p & ~q
    return out


def _make_manifold(labels: np.ndarray, may_add: np.ndarray, depth: np.ndarray | None = None) -> int:
    """Make the core's boundary a manifold at every vertex (cells meeting by an edge or
    a corner only would share pillow corners that must be two): cells are put in where
    ``may_add`` allows (wholly inside the surface: the table's fix), else taken out (to
    OUTSIDE): where the kept cells round a vertex fall in groups, all but the largest.
    Given ``depth`` (per cell [m], its shallowest corner's), also the fewest other cells
    that may go in where the table's fix may not, and where cells must go all but the
    group holding the deepest cell, then the shallowest cells (on the bunny at 2 mm a
    cell 0.5 h deep went by size, touching the body by an edge there and by a face
    elsewhere; its walls' pillow faces then spanned the ear).
    Returns how many were taken out."""
    taken = 0
    for _ in range(100):
        pattern = _block_patterns(labels == KEPT)
        fixed = _MANIFOLD_ADD[pattern]
        if np.array_equal(_MANIFOLD_REMOVE[pattern], pattern):
            return taken
        add = _scatter_blocks(fixed & ~pattern) & (labels == OUTSIDE) & may_add
        if add.any():
            labels[add] = KEPT
            continue
        if depth is not None:  # the table's one fix needs a cell that may not go in: another that may
            add = _scatter_blocks(_fewest_additions(pattern, _block_patterns((labels == OUTSIDE) & may_add)))
            add &= (labels == OUTSIDE) & may_add
            if add.any():
                labels[add] = KEPT
                continue
        out = pattern & ~_MANIFOLD_REMOVE[pattern]
        if depth is not None:
            out = _keep_deepest(pattern, out, depth)
        remove = _scatter_blocks(out) & (labels == KEPT)
        taken += int(remove.sum())
        labels[remove] = OUTSIDE
    return taken

def _neighbour_label(labels: np.ndarray, axis: int, side: int) -> np.ndarray:
    """The label of each cell's neighbour across its (axis, side) face; OUTSIDE past the grid.
    labels is indexed (k, j, i), axis 0 = x = i."""
    arr_axis = 2 - axis
    out = np.full_like(labels, OUTSIDE)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    if side == 1:
        src[arr_axis], dst[arr_axis] = slice(1, None), slice(None, -1)
    else:
        src[arr_axis], dst[arr_axis] = slice(None, -1), slice(1, None)
    out[tuple(dst)] = labels[tuple(src)]
    return out


def _core_faces(labels: np.ndarray, cells_all: np.ndarray) -> tuple[dict, np.ndarray]:
    """The boundary faces of the KEPT cells by what lies across them ({label: (F, 4)},
    outward counter-clockwise), and the grid cell each OUTSIDE face belongs to."""
    flat = labels.ravel()
    kept_mask = flat == KEPT
    quads = {OUTSIDE: [], CAVITY: [], POCKET: []}
    owner = []
    for axis in range(3):
        for side in (0, 1):
            across = _neighbour_label(labels, axis, side).ravel()
            for kind in quads:
                sel = np.flatnonzero(kept_mask & (across == kind))
                if len(sel):
                    quads[kind].append(cells_all[sel][:, HEX_FACES[2 * axis + side]])
                    if kind == OUTSIDE:
                        owner.append(sel)
    quads = {k: (np.concatenate(v) if v else np.zeros((0, 4), dtype=np.int64)) for k, v in quads.items()}
    return quads, (np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64))


def _core_vertex_normals(grid: np.ndarray, q: np.ndarray, stair: np.ndarray) -> np.ndarray:
    """The core's outward unit normal at each vertex ``stair`` of its outer faces ``q``
    (the sum of the faces' normals: a staircase's, along an axis, an edge's bisector or
    a corner's diagonal)."""
    qx = grid[q]
    face_normal = np.cross(qx[:, 2] - qx[:, 0], qx[:, 3] - qx[:, 1])
    vertex_normal = np.zeros((len(grid), 3))
    for c in range(4):
        np.add.at(vertex_normal, q[:, c], face_normal)
    vertex_normal = vertex_normal[stair]
    norm = np.linalg.norm(vertex_normal, axis=1, keepdims=True)  # 0 where a relaxed core's face normals cancel
    return np.where(norm > 0.0, vertex_normal / np.maximum(norm, 1e-300), 0.0)


def _surface_targets(q_in: SurfaceQuery, grid: np.ndarray, q: np.ndarray, stair: np.ndarray, h: float) -> np.ndarray:
    """Where each core vertex on the outer faces ``q`` goes: its closest surface point,
    or, where that lies behind the core's face (a thin wall's other side, which would
    fold the pillow), the surface along the core's outward vertex normal."""
    target, _, _, _ = q_in.query(grid[stair])
    vertex_normal = _core_vertex_normals(grid, q, stair)
    step = target - grid[stair]
    behind = np.einsum("ij,ij->i", step, vertex_normal) < 0.3 * np.linalg.norm(step, axis=1)
    if behind.any():
        t_hit = q_in.rays(grid[stair][behind], vertex_normal[behind], 3.0 * h)
        hit = t_hit < 3.0 * h
        fixed = target[behind]
        fixed[hit] = grid[stair][behind][hit] + t_hit[hit, None] * vertex_normal[behind][hit]
        target[behind] = fixed
    return target


def _outer_face_graph(num_grid: int, q: np.ndarray, stair: np.ndarray):
    """The outer faces ``q`` (grid numbering) as a graph on their vertices ``stair``:
    (local: grid vertex -> its row in ``stair`` or -1, the faces in rows, their edges
    (E, 2) each once, each vertex's degree)."""
    local = np.full(num_grid, -1, dtype=np.int64)
    local[stair] = np.arange(len(stair))
    ql = local[q]
    edges = np.unique(np.sort(np.concatenate([ql[:, [0, 1]], ql[:, [1, 2]], ql[:, [2, 3]], ql[:, [3, 0]]]), axis=1),
                      axis=0)
    return local, ql, edges, np.bincount(edges.ravel(), minlength=len(stair)).astype(np.float64)


def _neighbour_sum(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Each vertex's sum of ``values`` over its neighbours along ``edges`` (E, 2)."""
    total = np.zeros_like(values)
    np.add.at(total, edges[:, 0], values[edges[:, 1]])
    np.add.at(total, edges[:, 1], values[edges[:, 0]])
    return total


def _grow(mask: np.ndarray, edges: np.ndarray, rings: int) -> np.ndarray:
    """``mask`` (bool per vertex) with the vertices up to ``rings`` edges from it."""
    for _ in range(rings):
        grown = mask.copy()
        grown[edges[:, 0]] |= mask[edges[:, 1]]
        grown[edges[:, 1]] |= mask[edges[:, 0]]
        mask = grown
    return mask


def _fit_rims(q_in: SurfaceQuery, grid: np.ndarray, q: np.ndarray, stair: np.ndarray, pillow: np.ndarray,
              target: np.ndarray, h: float, ijk: np.ndarray, slides: tuple = (), held: np.ndarray | None = None,
              sweeps: int = RIM_SWEEPS, snapped: np.ndarray | None = None) -> np.ndarray:
    """Re-chooses the surface point of the outer vertices where the pillow's outer faces
    cut a chord (an edge's midpoint or a face's centre) more than ``CHORD_REFIT`` h from
    the surface, and of their neighbours: where a rim or a fillet turns within a cell or
    two, neighbouring core vertices' closest points fall on the two flanks and the face
    between them spans the rim (0.65 h off on the teardrop at 4 mm).

    Each such vertex takes, of its candidates on the surface (the current target, its
    closest point, the hit along the core's vertex normal, and the closest point to the
    mean of its neighbours on the outer faces, which lands on the rim between them),
    the one that keeps its pillow cells' smallest quality highest up to ``QUALITY_ENOUGH``
    and then makes its chords shortest. Vertices move one colour at a time (grid
    parity: a face's four corners have four colours), so each trial is measured on
    exactly the cells and faces it changes.

    ``slides`` (fractions): each vertex also tries the surface point nearest to the point
    that fraction of the way to each of its neighbours. Where a fillet turns within a
    cell or two, or between the vertices snapped onto a crease, one chord spans most of
    the arc and every candidate above keeps its ends on the flanks; sliding its ends
    towards each other (and their other neighbours after them, sweep by sweep) spreads
    the outer vertices along the arc. ``held`` (S,) bool: vertices left where they are.
    ``snapped`` (S,) bool: the vertices snapped onto a crease, left where they are unless
    one of their chords is still more than ``ON_SURFACE_TOL`` h off (the issue's bar): there
    the snap did not draw the crease in (the bunny's scan has 1 121 chains of edges over
    ``CREASE_ANGLE``, and at 2.5 mm 119 of the 135 outer faces more than 0.15 h off with
    their corners' normals agreeing had a snapped corner); with them slid too its outer
    triangles more than 0.15 h off went 243 -> 207 (233 -> 175 at 2 mm), the input's samples
    1 487 -> 1 341 (1 229 -> 1 081), and the worst below the ears 0.333 -> 0.241 h (0.338 ->
    0.186 h); the icospheres, hollow ball, faceted sphere, teardrops and mounds build
    bit-identically, the box at 3 mm 0.132 -> 0.104 h. All of them free moved the faceted
    sphere too (0.127 -> 0.121 h, but ball_press's largest skin stretch 1.413 -> 1.534).
    ``sweeps``: at most this many sweeps."""
    _, ql, edges, degree = _outer_face_graph(len(grid), q, stair)
    outer = pillow[:, 4:] - len(grid)
    colour = (ijk[:, 0] % 2) + 2 * (ijk[:, 1] % 2) + 4 * (ijk[:, 2] % 2)

    def measures(t, cell_rows, e, f):
        """Per vertex: the smallest quality of its pillow cells among ``cell_rows``, that
        of the triangles of its faces ``f`` (the body's outer triangles; a skinny one
        skews the skin's stretch), and the largest chord [m] of its edges ``e`` and ``f``.
        ``t`` (S, 3) gives (S,) each; a stack of trials (K, S, 3) gives (K, S) each, measured
        together (one call per colour and sweep: per trial, the calls' overhead was most of
        the fit's time)."""
        single = t.ndim == 2
        ts = t[None] if single else t
        k, n = len(ts), len(stair)
        flat = ts.reshape(-1, 3)
        off = (np.arange(k) * n)[:, None]  # trial k's vertex v is row k n + v of ``flat``
        cells = pillow[cell_rows]  # their own corners only (not the whole grid copied per trial)
        inner = np.broadcast_to(grid[cells[:, :4]], (k,) + cells[:, :4].shape + (3,))
        corner_x = np.concatenate([inner, flat[off[:, :, None] + (cells[:, 4:] - len(grid))[None]]], axis=2)
        corner_x = corner_x.reshape(-1, 3)
        cq = cell_quality(corner_x, np.arange(len(corner_x)).reshape(-1, 8), h)
        worst = np.full(k * n, np.inf)
        for c in range(4):
            np.minimum.at(worst, (off + outer[cell_rows, c][None]).ravel(), cq)
        tri = np.full(k * n, np.inf)
        for corners in ((0, 1, 2), (0, 2, 3)):
            tq = triangle_quality(flat[off[:, :, None] + f[:, list(corners)][None]].reshape(-1, 3, 3))
            for c in corners:
                np.minimum.at(tri, (off + f[:, c][None]).ravel(), tq)
        mid = np.concatenate([0.5 * (flat[off + e[:, 0][None]] + flat[off + e[:, 1][None]]),
                              flat[off[:, :, None] + f[None]].mean(axis=2)], axis=1).reshape(-1, 3)
        closest, face, _, _ = q_in.query(mid, max_distance=h, signed=False)
        d = np.where(face >= 0, np.linalg.norm(mid - closest, axis=1), h).reshape(k, -1)
        chord = np.zeros(k * n)
        np.maximum.at(chord, (off + e[:, 0][None]).ravel(), d[:, :len(e)].ravel())
        np.maximum.at(chord, (off + e[:, 1][None]).ravel(), d[:, :len(e)].ravel())
        for c in range(4):
            np.maximum.at(chord, (off + f[:, c][None]).ravel(), d[:, len(e):].ravel())
        out = worst.reshape(k, n), tri.reshape(k, n), chord.reshape(k, n)
        return tuple(a[0] for a in out) if single else out

    _, _, chord = measures(target, np.zeros(0, dtype=np.int64), edges, ql)
    active = _grow(chord > CHORD_REFIT * h, edges, 1)
    if held is not None:
        active &= ~held
    if snapped is not None:  # a snap whose chords are within the bar drew its crease in
        active &= ~(snapped & (chord <= ON_SURFACE_TOL * h))
    if not active.any():
        return target
    cell_rows = np.flatnonzero(active[outer].any(axis=1))
    e_near, f_near = edges[active[edges].any(axis=1)], ql[active[ql].any(axis=1)]
    closest, _, _, _ = q_in.query(grid[stair], signed=False)
    normal = _core_vertex_normals(grid, q, stair)
    t_hit = q_in.rays(grid[stair], normal, 3.0 * h)
    along = np.where((t_hit < 3.0 * h)[:, None], grid[stair] + t_hit[:, None] * normal, closest)
    target = target.copy()
    worst, tri, chord = measures(target, cell_rows, e_near, f_near)
    tri_floor = np.minimum(tri, TRIANGLE_FLOOR)  # no re-choice makes a face's triangle skinnier than this
    # Each vertex's neighbours on the outer faces, padded with itself (S, largest degree).
    e2 = np.concatenate([edges, edges[:, ::-1]])
    e2 = e2[np.lexsort((e2[:, 1], e2[:, 0]))]
    rank = np.arange(len(e2)) - np.searchsorted(e2[:, 0], e2[:, 0])
    nbr = np.repeat(np.arange(len(stair))[:, None], int(degree.max()), axis=1)
    nbr[e2[:, 0], rank] = e2[:, 1]
    by_colour = []  # each colour's vertices, and the cells, edges and faces they touch
    for col in range(8):
        m = (colour == col) & active
        by_colour.append((m, (cell_rows[m[outer[cell_rows]].any(axis=1)], e_near[m[e_near].any(axis=1)],
                              f_near[m[f_near].any(axis=1)])))
    for _ in range(sweeps):
        mean = _neighbour_sum(target, edges)
        mean /= degree[:, None]
        between, _, _, _ = q_in.query(mean, signed=False)
        far = np.linalg.norm(between - mean, axis=1) > 0.5 * h  # not across a thin part to its far side
        between[far] = target[far]
        changed = 0
        for col, (m, near) in enumerate(by_colour):
            if not m.any():
                continue
            best, best_worst, best_chord = target[m], worst[m], chord[m]
            candidates = [closest[m], along[m], between[m]]  # each: its points for this colour's vertices
            if slides:  # along the surface towards each neighbour (a padded one is the vertex itself)
                idx = np.flatnonzero(m)
                here = target[idx]
                goal = np.concatenate([here + fraction * (target[nbr[idx, j]] - here)
                                       for j in range(nbr.shape[1]) for fraction in slides])
                slid, sface, _, _ = q_in.query(goal, max_distance=h, signed=False)  # all in one query
                slid[sface < 0] = np.tile(here, (len(goal) // max(len(idx), 1), 1))[sface < 0]
                candidates += np.split(slid, nbr.shape[1] * len(slides))
            trials = np.repeat(target[None], len(candidates), axis=0)
            for k, candidate in enumerate(candidates):
                trials[k][m] = candidate
            ws, tqs, cs = measures(trials, *near)
            for k, candidate in enumerate(candidates):
                w, tq, c = ws[k][m], tqs[k][m], cs[k][m]
                a, b = np.minimum(w, QUALITY_ENOUGH), np.minimum(best_worst, QUALITY_ENOUGH)
                better = ((a > b + 1e-9) | ((a >= b - 1e-9) & (c < best_chord - 1e-3 * h))) & (tq >= tri_floor[m])
                best, best_worst, best_chord = (np.where(better[:, None], candidate, best),
                                                np.where(better, w, best_worst), np.where(better, c, best_chord))
                changed += int(better.sum())
            target[m] = best
            worst, _, chord = measures(target, cell_rows, e_near, f_near)
        if not changed:
            break
    return target


def _fit_rims_paired(q_in: SurfaceQuery, grid: np.ndarray, q: np.ndarray, stair: np.ndarray, core: np.ndarray,
                     pillow: np.ndarray, target: np.ndarray, h: float, held: np.ndarray, fixed: np.ndarray,
                     sweeps: int) -> tuple[np.ndarray, np.ndarray]:
    """After ``_fit_rims``: an outer face still more than ``ON_SURFACE_TOL`` h off the surface
    (its worst of 5 x 5 bilinear samples) whose corners' surface normals agree has a
    corner moved towards the surface point nearest its worst sample (``PAIRED_STEPS`` of
    the way, each put back onto the surface), and that corner's inner vertex (a core
    corner) moved by ``PAIRED_SHARES`` of the same step, so the pillow cell shears rather
    than folds: moved alone, the outer vertex folded its cells and ``_fit_rims``' quality
    rule refused it (174 times on the bunny at 2.5 mm, of the faces whose normals agree;
    the sliding pass's 0.05 hold 78 more). Of a face's corners and their trials the one
    that brings their faces' worst sample nearest the surface is kept, where every cell it
    changes (core and pillow) stays at or above ``RELAX_FLOOR`` (or what it was) and its
    outer triangles above ``TRIANGLE_FLOOR`` (or what they were). Snapped crease vertices
    may move too: the measure is their faces' dense samples, so a snap moves only where
    its faces come nearer the surface (the bunny at 2.5 mm: outer triangles beyond 0.15 h
    207 -> 174 with the snaps held, 139 with them free). Grid vertices in ``held`` (N,)
    bool and outer vertices in ``fixed`` (S,) bool stay where they are. ``sweeps``: at
    most this many passes over the faces beyond the bar.
    Returns (positions of the grid vertices (N, 3) [m], targets (S, 3) [m])."""
    n = len(grid)
    _, ql, _, _ = _outer_face_graph(n, q, stair)
    x = np.concatenate([grid, target])
    uv = np.array([(a, b) for a in np.linspace(0.0, 1.0, 5) for b in np.linspace(0.0, 1.0, 5)])
    u, w = uv[:, 0][None, :, None], uv[:, 1][None, :, None]

    def worst(p):  # p (F, 4, 3) faces' corners (cyclic): per face the largest distance of its samples [m], that sample
        s = (1 - u) * ((1 - w) * p[:, None, 0] + w * p[:, None, 3]) + u * ((1 - w) * p[:, None, 1] + w * p[:, None, 2])
        closest, _, _, _ = q_in.query(s.reshape(-1, 3), max_distance=2.0 * h, signed=False)
        d = np.linalg.norm(s.reshape(-1, 3) - closest, axis=1).reshape(len(p), -1)
        k = d.argmax(axis=1)
        return d[np.arange(len(p)), k], s[np.arange(len(p)), k]

    def tri(p):  # p (F, 4, 3): per face the smaller quality of its two triangles
        return np.minimum(triangle_quality(p[:, [0, 1, 2]]), triangle_quality(p[:, [0, 2, 3]]))

    def rows_of(table):  # per value, the rows of ``table`` (R, C) holding it
        order = np.argsort(table.ravel(), kind="stable")
        flat = table.ravel()[order]
        return lambda v: order[np.searchsorted(flat, v):np.searchsorted(flat, v + 1)] // table.shape[1]

    faces_of, pillow_of, core_of = rows_of(ql), rows_of(pillow[:, 4:] - n), rows_of(core)
    steps, shares = np.array(PAIRED_STEPS), np.array(PAIRED_SHARES)
    for _ in range(sweeps):
        d, at = worst(x[n + ql])
        _, face, bary, _ = q_in.query(x[n:], signed=False)
        tn = q_in.normals(face, bary)[ql]  # a face whose corners' normals disagree spans a thin part's two sides
        agree = np.einsum("fai,fbi->fab", tn, tn).reshape(len(ql), -1).min(axis=1) >= 0.0
        bad = np.flatnonzero((d > ON_SURFACE_TOL * h) & agree)
        if len(bad) == 0:
            break
        rim, _, _, _ = q_in.query(at[bad], signed=False)
        changed = 0
        for i in np.argsort(-d[bad]):
            best = None
            for v in ql[bad[i]]:
                g = stair[v]
                if held[g] or fixed[v]:
                    continue
                fv = ql[faces_of(v)]
                cells = np.concatenate([core[core_of(g)], pillow[pillow_of(v)]])
                q0 = cell_quality(x, cells, h)
                d0 = worst(x[n + fv])[0].max()
                t0 = tri(x[n + fv]).min()
                out, _, _, _ = q_in.query(x[n + v] + steps[:, None] * (rim[i] - x[n + v]), signed=False)
                out = np.repeat(out, len(shares), axis=0)  # (K, 3) trials: each step with each share
                inner = x[g] + np.tile(shares, len(steps))[:, None] * (out - x[n + v])
                pc = np.repeat(x[cells][None], len(out), axis=0)  # (K, C, 8, 3)
                pc = np.where((cells == g)[None, :, :, None], inner[:, None, None], pc)
                pc = np.where((cells == n + v)[None, :, :, None], out[:, None, None], pc)
                q1 = cell_quality(pc.reshape(-1, 3), np.arange(pc.size // 3).reshape(-1, 8), h).reshape(len(out), -1)
                pf = np.repeat(x[n + fv][None], len(out), axis=0)  # (K, F, 4, 3)
                pf = np.where((fv == v)[None, :, :, None], out[:, None, None], pf)
                ok = (q1 >= np.minimum(RELAX_FLOOR, q0) - 1e-12).all(axis=1)
                ok &= tri(pf.reshape(-1, 4, 3)).reshape(len(out), -1).min(axis=1) >= min(t0, TRIANGLE_FLOOR)
                if not ok.any():
                    continue
                d1 = worst(pf[ok].reshape(-1, 4, 3))[0].reshape(int(ok.sum()), -1).max(axis=1)
                k = int(d1.argmin())
                if d1[k] < d0 - 1e-3 * h and (best is None or d1[k] < best[0]):
                    best = (d1[k], v, g, out[ok][k], inner[ok][k])
            if best is not None:
                _, v, g, xo, xi = best
                x[n + v], x[g] = xo, xi
                changed += 1
        if not changed:
            break
    return x[:n], x[n:]


def feature_lines(vertices: np.ndarray, triangles: np.ndarray, angle: float | None = None,
                  min_length: float = 0.0) -> tuple[list, np.ndarray]:
    """The surface's creases: its edges whose two triangles' normals differ by more
    than ``angle`` [deg] (default ``CREASE_ANGLE``), chained into polylines.

    A chain runs between break points (a vertex where other than two crease edges meet,
    or where the chain turns by more than ``CORNER_TURN``) or round a closed loop;
    chains shorter than ``min_length`` [m] are left out (a scan's noise makes short
    creases of a triangle or two that no lattice of cells resolves).
    Returns (chains: a list of vertex index arrays, a loop's first index repeated at
    its end; corners: the vertex indices where kept chains break at a junction or a
    turn, the points a chain's vertices are snapped onto first)."""
    angle = CREASE_ANGLE if angle is None else angle
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    p = v[t]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    f = np.tile(np.arange(len(t)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, f = e[order], f[order]
    pair = np.flatnonzero(np.all(e[1:] == e[:-1], axis=1))  # an edge's two triangles (a closed manifold's every edge)
    cos = np.einsum("ij,ij->i", n[f[pair]], n[f[pair + 1]])
    crease = e[pair[cos < np.cos(np.radians(angle))]]
    if len(crease) == 0:
        return [], np.zeros(0, dtype=np.int64)
    nbrs: dict = {}
    for a, b in crease:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))

    def turns(a):  # a chain vertex whose two crease edges meet at more than CORNER_TURN
        b, c = nbrs[a]
        d1, d2 = v[a] - v[b], v[c] - v[a]
        return np.dot(d1, d2) < np.cos(np.radians(CORNER_TURN)) * np.linalg.norm(d1) * np.linalg.norm(d2)

    breaks = {a for a, nb in nbrs.items() if len(nb) != 2 or turns(a)}
    used, chains = set(), []
    for start in sorted(breaks) + sorted(nbrs):  # chains from break points first, then the loops left
        for nxt in nbrs[start]:
            if (min(start, nxt), max(start, nxt)) in used:
                continue
            chain, prev, cur = [start], start, nxt
            used.add((min(start, nxt), max(start, nxt)))
            while True:
                chain.append(cur)
                if cur in breaks or cur == start:
                    break
                step = [w for w in nbrs[cur] if w != prev and (min(cur, w), max(cur, w)) not in used]
                if not step:
                    break
                used.add((min(cur, step[0]), max(cur, step[0])))
                prev, cur = cur, step[0]
            chains.append(np.array(chain, dtype=np.int64))
    chains = [c for c in chains if np.linalg.norm(np.diff(v[c], axis=0), axis=1).sum() >= min_length]
    ends = np.unique(np.concatenate([c[[0, -1]] for c in chains])) if chains else np.zeros(0, dtype=np.int64)
    return chains, np.array([a for a in ends if a in breaks and len(nbrs[a]) >= 2], dtype=np.int64)


def _pairs_within(a: np.ndarray, b: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (i, j, distance) with |a_i - b_j| < r, through buckets of size r (each point
    of ``a`` looks into the 27 buckets round its own)."""
    lo = np.minimum(a.min(axis=0), b.min(axis=0)) - r
    span = int(np.ceil(np.max(np.maximum(a.max(axis=0), b.max(axis=0)) - lo) / r)) + 3

    def key(c):
        return (c[:, 0] * span + c[:, 1]) * span + c[:, 2]

    kb = key(np.floor((b - lo) / r).astype(np.int64))
    order = np.argsort(kb, kind="stable")
    kb = kb[order]
    ca = np.floor((a - lo) / r).astype(np.int64)
    ii, jj = [], []
    for d in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T:
        k = key(ca + d)
        start, stop = np.searchsorted(kb, k, "left"), np.searchsorted(kb, k, "right")
        count = stop - start
        i = np.repeat(np.arange(len(a)), count)
        j = order[np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())]
        ii.append(i)
        jj.append(j)
    i, j = np.concatenate(ii), np.concatenate(jj)
    dist = np.linalg.norm(a[i] - b[j], axis=1)
    keep = dist < r
    return i[keep], j[keep], dist[keep]


def _closest_on_segments(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each point's closest point (N, 3) on the segments a_k b_k (K, 3) (all of them)."""
    best = np.full(len(x), np.inf)
    out = x.copy()
    ab = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    for k in range(len(a)):  # few segments per chain: a loop over them, vectorised over the points
        s = np.clip((x - a[k]) @ ab[k] / length2[k], 0.0, 1.0)
        c = a[k] + s[:, None] * ab[k]
        d = np.einsum("ij,ij->i", x - c, x - c)
        better = d < best
        best[better], out[better] = d[better], c[better]
    return out


def _face_split_quality(t: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per quad face ``f`` (F, 4) of points ``t``: the smaller triangle_quality of its two
    triangles split along the 0-2 diagonal, and along the 1-3 one."""
    along_02 = np.minimum(triangle_quality(t[f[:, [0, 1, 2]]]), triangle_quality(t[f[:, [0, 2, 3]]]))
    along_13 = np.minimum(triangle_quality(t[f[:, [0, 1, 3]]]), triangle_quality(t[f[:, [1, 2, 3]]]))
    return along_02, along_13


def _fit_creases(q_in: SurfaceQuery, grid: np.ndarray, q: np.ndarray, stair: np.ndarray, pillow: np.ndarray,
                 target: np.ndarray, h: float, ijk: np.ndarray, chains: list,
                 corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Snaps outer vertices onto the surface's creases (``feature_lines``): a crease
    that runs across an outer face is otherwise cut by its chord (``_fit_rims`` only
    chooses among closest points, normal hits and neighbours' means, none of which
    lands on a crease). First each crease corner (a junction or a turn) is snapped
    onto by the nearest of the outer vertices within ``CREASE_REACH`` h whose move
    passes the guard (up to four tried, nearest first); then, along each chain sampled
    every quarter h, each sample's nearest outer vertex within ``CREASE_REACH`` h not
    yet moved goes to its closest point on that chain (or half, then a quarter of the
    way, each put back onto the surface, where the whole move fails the guard). The
    guard: the vertex's pillow cells stay above ``QUALITY_ENOUGH`` (or what they were,
    and never folded) and each of its outer faces keeps a split (the diagonal is
    chosen after, ``_choose_diagonals``) whose triangles stay above ``CREASE_TRIANGLE_FLOOR``
    (or what they were). Moves are tried one colour at a time (as in ``_fit_rims``: a
    face's corners differ in colour, so each is measured on exactly what it changes).
    Returns (targets, which outer vertices moved); ``target`` itself where no crease
    is near (nothing changes there)."""
    if not chains:
        return target, np.zeros(len(stair), dtype=bool)
    v = q_in.vertices
    reach = CREASE_REACH * h
    _, ql, _, _ = _outer_face_graph(len(grid), q, stair)
    outer = pillow[:, 4:] - len(grid)
    colour = (ijk[:, 0] % 2) + 2 * (ijk[:, 1] % 2) + 4 * (ijk[:, 2] % 2)
    # Which outer vertices each corner and each chain sample may move, nearest first.
    corner_pairs = _pairs_within(v[corners], target, CORNER_REACH * h) if len(corners) else None
    line_goal = np.full((len(stair), 3), np.nan)
    samples, sample_chain = [], []
    for c, chain in enumerate(chains):
        a, b = v[chain[:-1]], v[chain[1:]]
        pieces = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / (0.25 * h)).astype(np.int64))
        s = np.concatenate([np.arange(k) / k for k in pieces])
        seg = np.repeat(np.arange(len(a)), pieces)
        samples.append(np.concatenate([a[seg] + s[:, None] * (b - a)[seg], v[chain[-1:]]]))
        sample_chain.append(np.full(len(samples[-1]), c))
    samples, sample_chain = np.concatenate(samples), np.concatenate(sample_chain)
    i, j, d = _pairs_within(samples, target, reach)
    order = np.lexsort((d, i))
    i, j = i[order], j[order]
    first = np.r_[True, i[1:] != i[:-1]] if len(i) else np.zeros(0, dtype=bool)
    vj, cj = j[first], sample_chain[i[first]]
    order = np.lexsort((cj, vj))  # a vertex two chains reach takes the first chain's
    vj, cj = vj[order], cj[order]
    keep = np.r_[True, vj[1:] != vj[:-1]] if len(vj) else np.zeros(0, dtype=bool)
    vj, cj = vj[keep], cj[keep]
    for c in np.unique(cj):
        near = vj[cj == c]
        line_goal[near] = _closest_on_segments(target[near], v[chains[c][:-1]], v[chains[c][1:]])
    maybe = ~np.isnan(line_goal[:, 0])
    if corner_pairs is not None:
        maybe[corner_pairs[1]] = True
    if not maybe.any():
        return target, np.zeros(len(stair), dtype=bool)
    cell_rows = np.flatnonzero(maybe[outer].any(axis=1))
    faces = ql[maybe[ql].any(axis=1)]

    def measures(t):
        worst = np.full(len(stair), np.inf)
        cq = cell_quality(np.concatenate([grid, t]), pillow[cell_rows], h)
        for c in range(4):
            np.minimum.at(worst, outer[cell_rows, c], cq)
        tri = np.full(len(stair), np.inf)
        tq = np.maximum(*_face_split_quality(t, faces))
        for c in range(4):
            np.minimum.at(tri, faces[:, c], tq)
        return worst, tri

    target = target.copy()
    worst, tri = measures(target)
    floor_cell, floor_tri = np.minimum(worst, QUALITY_ENOUGH), np.minimum(tri, CREASE_TRIANGLE_FLOOR)
    moved = np.zeros(len(stair), dtype=bool)

    def try_moves(idx, goal, fractions):
        """Moves the outer vertices ``idx`` (distinct) towards ``goal`` where the guard
        allows; returns which moved."""
        done = np.zeros(len(idx), dtype=bool)
        for col in range(8):
            sel = np.flatnonzero(colour[idx] == col)
            if len(sel) == 0:
                continue
            m, start = idx[sel], target[idx[sel]].copy()
            todo = np.ones(len(sel), dtype=bool)
            for fraction in fractions:
                point = start + fraction * (goal[sel] - start)
                if fraction < 1.0:  # part way between a flank and the crease: back onto the surface
                    point = q_in.query(point, signed=False)[0]
                trial = target.copy()
                trial[m[todo]] = point[todo]
                w, tq = measures(trial)
                ok = todo & (w[m] >= floor_cell[m]) & (w[m] > 0.0) & (tq[m] >= floor_tri[m])
                target[m[ok]] = point[ok]
                done[sel[ok]] = True
                todo &= ~ok
                if not todo.any():
                    break
        moved[idx[done]] = True
        return done

    if corner_pairs is not None:
        i, j, d = corner_pairs
        order = np.lexsort((d, i))
        i, j = i[order], j[order]
        rank = np.arange(len(i)) - np.searchsorted(i, i)  # 0 for a corner's nearest vertex, 1 the next, ...
        snapped = np.zeros(len(corners), dtype=bool)
        for k in range(4):
            pick = (rank == k) & ~snapped[i] & ~moved[j]
            ci, vj = i[pick], j[pick]
            _, first = np.unique(vj, return_index=True)  # a vertex two corners pick takes the first
            ci, vj = ci[first], vj[first]
            ok = try_moves(vj, v[corners[ci]], (1.0,))
            snapped[ci[ok]] = True
    line = np.flatnonzero(~np.isnan(line_goal[:, 0]) & ~moved)
    try_moves(line, line_goal[line], (1.0, 0.5, 0.25))
    return target, moved


def _choose_diagonals(q_in: SurfaceQuery, x: np.ndarray, quads: np.ndarray, h: float,
                      on_crease: np.ndarray) -> np.ndarray:
    """Per outer quad (Q, 4) of points ``x``: True where it is split along its 1-3
    diagonal rather than 0-2 (the builder's default): where the default split's chord
    (its diagonal's midpoint or a triangle's centroid) lies more than ``CHORD_REFIT`` h
    off the surface and the other split's lies nearer, by more than 1e-3 h, without a
    triangle skinnier than ``TRIANGLE_FLOOR`` (or than the default's). Where a crease
    runs along a quad's diagonal (two opposite corners snapped onto it) this splits the
    quad along the crease; on a fillet turning within a cell it takes the diagonal
    along the fillet. A quad with a corner snapped onto a crease (``on_crease`` (Q,))
    whose default split has a triangle below ``CREASE_TRIANGLE_FLOOR`` takes the other
    split where that one's is better (``_fit_creases`` guarantees one split above it)."""
    if len(quads) == 0:
        return np.zeros(0, dtype=bool)

    def chord(tris):  # per quad, its two triangles' (Q, 2, 3) farthest diagonal midpoint or centroid
        p = x[tris]
        d = [q_in.distance(p[:, k].mean(axis=1)) for k in range(2)]
        return np.maximum.reduce(d + [q_in.distance(0.5 * (p[:, 0, 0] + p[:, 0, 2]))])

    default = chord(np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=1))
    other = chord(np.stack([quads[:, [0, 1, 3]], quads[:, [1, 2, 3]]], axis=1))
    q02, q13 = _face_split_quality(x, quads)
    by_chord = (default > CHORD_REFIT * h) & (other < default - 1e-3 * h) & (q13 >= np.minimum(q02, TRIANGLE_FLOOR))
    by_quality = on_crease & (q02 < CREASE_TRIANGLE_FLOOR) & (q13 > q02)
    keep_good = ~on_crease | (q13 >= np.minimum(q02, CREASE_TRIANGLE_FLOOR))
    return (by_chord & keep_good) | by_quality


def _split_along_13(body: Body, quads: np.ndarray) -> None:
    """Re-splits the body's surface quads ``quads`` (Q, 4), body numbering, along their
    1-3 diagonal in ``body.surface_triangles_np`` (and its device copy): the contact
    rule, the penetration probe and the USD's lattice surface see these triangles.
    The cells themselves (their volumes and springs) do not depend on the split."""
    import warp as wp

    tris = body.surface_triangles_np.astype(np.int64)
    half = len(tris) // 2  # boundary_triangles: every boundary face's (0, 1, 2), then its (0, 2, 3)
    faces = np.concatenate([tris[:half], tris[half:, 2:3]], axis=1)
    key = np.sort(faces, axis=1)
    want = np.sort(quads, axis=1)
    order = np.lexsort(key.T[::-1])
    sk = key[order]
    rows = np.searchsorted(sk.view([("", sk.dtype)] * 4).ravel(), want.view([("", want.dtype)] * 4).ravel())
    rows = order[rows]
    assert np.array_equal(key[rows], want), "an outer face missing from the body's surface"
    tris[rows] = quads[:, [0, 1, 3]]  # ``quads`` are outward counter-clockwise, as the body's faces
    tris[half + rows] = quads[:, [1, 2, 3]]
    body.surface_triangles_np = tris.astype(np.int32)
    body.surface_triangles = wp.array(body.surface_triangles_np, dtype=wp.int32, device=body.device)


def _smooth_on_surface(q_in, target, edges, degree, active, h, rounds):
    """Tangential smoothing of the outer vertices ``active`` (S,) bool: each round, each
    goes to the surface point closest to its neighbours' mean along ``edges`` (E, 2)
    (``degree`` (S,) of them) where that lies within 0.5 h of the mean (not across a
    thin part to its far side). A mean with no surface within h is left alone: the query
    then answers the point itself (face -1), which was taken for a surface point, and
    the vertex went off the surface by more than h (the bunny's ears: 16 vertices at
    2.5 mm and 15 at 2 mm, up to 1.52 h and 1.64 h off).
    Returns the targets (S, 3) [m]."""
    new_target = target.copy()
    for _ in range(rounds):
        mean = _neighbour_sum(new_target, edges)
        mean /= degree[:, None]
        closest, face, _, _ = q_in.query(mean[active], max_distance=h, signed=False)
        ok = (face >= 0) & (np.linalg.norm(closest - mean[active], axis=1) < 0.5 * h)
        idx = np.flatnonzero(active)[ok]
        new_target[idx] = closest[ok]
    return new_target


def _relax_pillow(q_in, grid, q, stair, core, pillow, target, h, floor, held):
    """Where pillow cells come out thin (below ``RELAX_BELOW``: on a staircase riser under a
    gently sloping surface the outer corners' closest points nearly coincide, so the
    cell is a sliver), the staircase under them is taken off the grid: the outer
    vertices there are smoothed along the surface (each to the closest surface point
    of its neighbours' mean, ``RELAX_ROUNDS``), each inner vertex (a core corner) moved
    to ``PILLOW_DEPTH`` h below its outer vertex along the surface normal, and the core
    vertices within ``CORE_RINGS`` edges of them relaxed by Jacobi rounds: the pillow
    cells then span two roughly parallel surfaces. A vertex whose move leaves any of
    its cells (core or pillow) below ``floor`` (or below what it was) is backed off,
    halving, six times, then not moved; an outer vertex the guard left on a chord more
    than ``ON_SURFACE_TOL`` h off the surface goes back onto it where its cells allow
    (``_guard_on_surface``).
    Grid vertices in ``held`` (N,) bool (a shell's cavity wall, the pocket's) stay where
    they are: the cavity's volume is the fill's starting point.
    Returns (positions of the grid vertices (N, 3) [m], targets (S, 3) [m])."""
    n = len(grid)
    local, _, edges, degree = _outer_face_graph(n, q, stair)
    x = grid.copy()
    x_all = np.concatenate([x, target])
    thin = cell_quality(x_all, pillow, h) < RELAX_BELOW
    if not thin.any():
        return x, target
    active = np.zeros(len(stair), dtype=bool)
    active[local[pillow[thin][:, :4].ravel()]] = True
    active = _grow(active, edges, RELAX_RINGS) & ~held[stair]
    new_target = _smooth_on_surface(q_in, target, edges, degree, active, h, RELAX_ROUNDS)
    _, face, bary, _ = q_in.query(new_target[active], max_distance=h, signed=False)
    normal = q_in.normals(face, bary)
    inner = x[stair].copy()
    inner[active] = new_target[active] - PILLOW_DEPTH * h * normal
    # The core vertices near the moved ones, relaxed with the moved ones held.
    core_edges = np.unique(np.sort(core[:, _HEX_EDGES].reshape(-1, 2), axis=1), axis=0)
    moved = np.zeros(n, dtype=bool)
    moved[stair[active]] = True
    on_stair = np.zeros(n, dtype=bool)
    on_stair[stair] = True
    free = _grow(moved, core_edges, CORE_RINGS) & ~on_stair & ~held
    x[stair] = inner
    core_degree = np.bincount(core_edges.ravel(), minlength=n).astype(np.float64)
    for _ in range(CORE_ROUNDS):
        x[free] = _neighbour_sum(x, core_edges)[free] / core_degree[free, None]
    # The guard: back off the moves of the vertices of any cell left below ``floor``.
    goal_x, goal_t = x.copy(), new_target
    beta = np.ones(n)  # per grid vertex; an outer vertex follows its inner one
    changed = free | moved
    cells = np.concatenate([core, pillow])

    def core_or_inner(v):  # an outer vertex's inner vertex (they move together), a grid vertex itself
        return np.where(v >= n, stair[np.clip(v - n, 0, len(stair) - 1)], v)

    rows = np.flatnonzero(changed[cells[:, :4]].any(axis=1) | changed[core_or_inner(cells[:, 4:])].any(axis=1))
    before = cell_quality(np.concatenate([grid, target]), cells[rows], h)
    attempt = 0
    while True:  # ends: from the seventh round on each round puts a moved vertex back where it was
        x = grid + beta[:, None] * (goal_x - grid)
        t = target + beta[stair][:, None] * (goal_t - target)
        bad = cell_quality(np.concatenate([x, t]), cells[rows], h) < np.minimum(floor, before)
        if not bad.any():
            break
        v = core_or_inner(cells[rows[bad]].ravel())
        v = v[changed[v]]
        beta[v] = 0.0 if attempt >= 6 else 0.5 * beta[v]
        attempt += 1
    return x, _guard_on_surface(q_in, x, t, beta[stair], cells[rows], np.minimum(floor, before), h)


def _guard_on_surface(q_in, x, t, beta, cells, floor, h):
    """The outer vertices that ``_relax_pillow``'s guard backed off part way (0 < ``beta``
    < 1) lie on the chord between two surface points, off the surface by its sag: where
    that is more than ``ON_SURFACE_TOL`` h (the bunny's ears: 38 vertices 0.15-0.75 h off at
    2.5 mm; all of its body's outer vertices beyond 0.15 h came from here) each goes to the
    surface point closest to it, one vertex at a time, the farthest off first, kept where
    its cells (rows ``cells`` of the core and pillow, over grid then outer vertices) stay
    at least ``floor`` (per cell: the guard's own, below zero for a cell folded before the
    relaxation). One at a time: moved together, neighbours on a fold failed where each
    alone passed (at 2.5 mm 22 of the 38 moved together, 28 one at a time; 94 cells left
    out, 98 together, 90 before).
    Returns the targets (S, 3) [m]."""
    n = len(x)
    part = np.flatnonzero((beta > 0.0) & (beta < 1.0))
    if len(part) == 0:
        return t
    closest, _, _, _ = q_in.query(t[part], max_distance=h, signed=False)
    sag = np.linalg.norm(closest - t[part], axis=1)
    on = np.flatnonzero((sag > ON_SURFACE_TOL * h) & (sag < h))  # h: the query's reach, a miss reads no closer
    if len(on) == 0:
        return t
    near = np.isin(cells[:, 4:] - n, part[on]).any(axis=1)  # the cells a move can change
    cells, floor = cells[near], floor[near]
    t = t.copy()
    for k in on[np.argsort(-sag[on], kind="stable")]:
        v = part[k]
        rows = np.flatnonzero((cells[:, 4:] - n == v).any(axis=1))
        chord = t[v].copy()
        t[v] = closest[k]
        if (cell_quality(np.concatenate([x, t]), cells[rows], h) < floor[rows]).any():
            t[v] = chord
    return t


def _max_filter(values: np.ndarray, reach: int) -> np.ndarray:
    """Each entry's largest value within ``reach`` entries along every axis (a box)."""
    out = values
    for axis in range(values.ndim):
        padded = np.pad(out, [(reach, reach) if a == axis else (0, 0) for a in range(values.ndim)],
                        constant_values=-np.inf)
        n = values.shape[axis]
        out = np.max([np.take(padded, np.arange(s, s + n), axis=axis) for s in range(2 * reach + 1)], axis=0)
    return out


def _keep_largest(labels: np.ndarray, source: str, h: float) -> int:
    """Keeps the core's largest face-connected piece (the rest to OUTSIDE); returns how
    many cells went."""
    comp = _face_components(labels == KEPT)
    kept_ids = comp[comp >= 0]
    if len(kept_ids) == 0:
        raise MeshError(source, f"no cell of spacing {h * 1e3:.4g} mm fits inside the surface")
    ids, sizes = np.unique(kept_ids, return_counts=True)
    largest = ids[np.argmax(sizes)]
    labels[(comp >= 0) & (comp != largest)] = OUTSIDE
    return int((comp >= 0).sum() - sizes.max())


def _thin_cells(q_in, grid, depth_g, labels, cells_all, h) -> np.ndarray:
    """The cells (bool, labels' shape) the core takes in thin parts (an ear): outside the
    core, no grid vertex within ``THIN_REACH`` cells deeper than ``THIN_BELOW`` h, and the
    centre at least ``THIN_CENTRE`` h inside. The cell centres in a flat sheet of
    thickness t with unit normal n are face-connected where t - 2 THIN_CENTRE h exceeds
    (|n_x| + |n_y| + |n_z|) h (a standard digital plane): 2.33 h at the worst tilt,
    where the 0.2 h corner rule needs 2.13 h for a single cell and leaves gaps."""
    nk, nj, ni = labels.shape
    local = _max_filter(depth_g.reshape(nk + 1, nj + 1, ni + 1), THIN_REACH).ravel()
    corner_depth = depth_g[cells_all]
    cand = np.flatnonzero((labels.ravel() == OUTSIDE) & (local[cells_all].max(axis=1) < THIN_BELOW * h)
                          & (corner_depth.max(axis=1) > 0.0))
    out = np.zeros(labels.size, dtype=bool)
    if len(cand) == 0:
        return out.reshape(labels.shape)
    centres = grid[cells_all[cand, 0]] + 0.5 * h
    closest, _, _, inside = q_in.query(centres)
    depth = np.where(inside, 1.0, -1.0) * np.linalg.norm(centres - closest, axis=1)
    out[cand[depth >= THIN_CENTRE * h]] = True
    return out.reshape(labels.shape)


def _thin_corners_in(q_in, grid, depth_g, labels, thin_cells, cells_all, h) -> np.ndarray:
    """Grid positions (N, 3) [m] with the corners of the kept thin cells that lie less than
    DEEP h inside moved to DEEP h below their closest surface point, along its inward
    normal (the pillow then has room above them everywhere), each backed off by halves
    (then not moved) where a core cell it touches would fall below RELAX_FLOOR.
    A corner of a cavity or pocket cell stays (their walls are held)."""
    x = grid.copy()
    rows = np.flatnonzero(thin_cells.ravel() & (labels.ravel() == KEPT))
    if len(rows) == 0:
        return x
    v = np.unique(cells_all[rows])
    walls = np.zeros(len(grid), dtype=bool)
    walls[cells_all[np.isin(labels.ravel(), (CAVITY, POCKET))].ravel()] = True
    v = v[(depth_g[v] < DEEP * h) & ~walls[v]]
    if len(v) == 0:
        return x
    closest, face, bary, _ = q_in.query(grid[v], signed=False)
    goal = closest - DEEP * h * q_in.normals(face, bary)
    core_rows = np.flatnonzero(labels.ravel() == KEPT)
    moved = np.zeros(len(grid), dtype=bool)
    moved[v] = True
    near = core_rows[moved[cells_all[core_rows]].any(axis=1)]
    beta = np.ones(len(v))
    local = np.full(len(grid), -1, dtype=np.int64)
    local[v] = np.arange(len(v))
    for attempt in range(8):
        x[v] = grid[v] + beta[:, None] * (goal - grid[v])
        bad = cell_quality(x, cells_all[near], h) < RELAX_FLOOR
        if not bad.any():
            break
        lv = local[cells_all[near[bad]].ravel()]
        lv = np.unique(lv[lv >= 0])
        beta[lv] = 0.0 if attempt >= 6 else 0.5 * beta[lv]
    return x


def _odd_corners(tn: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(F, 4) bool: the corners of the cells ``rows`` (F, 4) (their outer vertices) whose
    surface normal (``tn`` (S, 3), unit, per outer vertex) points against each of the
    three other corners', those three agreeing pairwise (a face with two corners on each
    side, a rim's, has none)."""
    pair = np.einsum("fai,fbi->fab", tn[rows], tn[rows])
    odd = np.zeros(rows.shape, dtype=bool)
    for c in range(4):
        others = [k for k in range(4) if k != c]
        agree = np.all([pair[:, a, b] > 0.0 for a in others for b in others if a < b], axis=0)
        odd[:, c] = agree & (pair[:, c, others] < 0.0).all(axis=1)
    return odd


def _two_sided(q_in, x, stair, pillow, target):
    """Which pillow cells' corners lie on the core's far side (``_split_two_sided``'s test).
    Returns (each pillow cell's core face's outward unit normal (F, 3), the cells' outer
    corners as rows into ``stair`` (F, 4), the surface normal at each target (S, 3), per
    cell and corner whether its core face points against the surface there or the corner is odd
    (``_odd_corners``) (F, 4) bool,
    per outer vertex whether it has a cell that does not (S,) bool)."""
    n = len(x)
    qx = x[pillow[:, [0, 1, 3, 2]]]  # each pillow cell's core face, outward
    fn = np.cross(qx[:, 2] - qx[:, 0], qx[:, 3] - qx[:, 1])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    rows = pillow[:, 4:] - n  # (F, 4) rows into stair / target
    _, face, bary, _ = q_in.query(target, signed=False)
    tn = q_in.normals(face, bary)
    # A corner's cell whose core face points against the surface at the corner's point
    # (-0.2: not a rim face, which stands square to both sides)
    against = np.einsum("fi,fci->fc", fn, tn[rows]) < -0.2
    # or a corner whose point lies on the far side from its cell's three others, which agree
    # (a riser of the core's staircase standing oblique to the sheet: its face points at
    # neither side, and that corner's core vertex lies nearer the far one)
    odd = _odd_corners(tn, rows)
    for c in range(4):
        odd[:, c] &= ~against[:, [k for k in range(4) if k != c]].any(axis=1)
    against |= odd
    serves_own = np.zeros(len(stair), dtype=bool)
    serves_own[rows[~against]] = True  # only a vertex with cells on both sides is split
    return fn, rows, tn, against, serves_own


def _split_two_sided(q_in, x, stair, pillow, target, h, on_crease):
    """Per-side pillow corners where the core is one cell thin. An outer vertex serves
    every pillow cell round its core vertex, at one surface point; where the core is
    one cell thin (a sheet 2-3 h thick: the bunny's ears) some of those cells' core faces
    point against the surface there (the sheet's other side), or have that corner alone
    on the other side from their three others (``_odd_corners``), and they fold or cut
    across the sheet. Those cells get a second outer vertex of their own, shared among them:
    the surface hit from the core vertex (``x``, the relaxed positions) along their faces'
    mean normal, against the first point's surface normal (across the sheet; the
    first ray runs along the sheet where the faces are a rim's) or along the far side's
    own normal at those cells' other corners (across a wedge, whose sides are not
    parallel), whichever leaves the cells round the vertex the higher smallest quality; kept where that raises their
    smallest quality or leaves it at least RELAX_FLOOR. The two sides' pillow cells then
    share the core vertex only (the outer surface opens by a sliver between them, as
    where a folded cell is left out).
    Returns (stair, target, pillow, on_crease, how many split), a row appended to
    ``stair`` (the core vertex once more) and ``target`` per second outer vertex."""
    n = len(x)
    fn, rows, tn, against, serves_own = _two_sided(q_in, x, stair, pillow, target)
    f_idx, c_idx = np.nonzero(against & serves_own[rows])
    if len(f_idx) == 0:
        return stair, target, pillow, on_crease, 0
    verts, inv = np.unique(rows[f_idx, c_idx], return_inverse=True)
    side_n = np.zeros((len(verts), 3))
    np.add.at(side_n, inv, fn[f_idx])
    side_n /= np.maximum(np.linalg.norm(side_n, axis=1, keepdims=True), 1e-300)
    # The far side's own normal: the mean surface normal at those cells' corners on that
    # side (across a wedge, not the first point's normal reversed)
    side_tn = np.zeros((len(verts), 3))
    for c in range(4):
        t_c = tn[rows[f_idx, c]]
        far = np.einsum("fi,fi->f", t_c, tn[rows[f_idx, c_idx]]) < 0.0
        np.add.at(side_tn, inv, np.where(far[:, None], t_c, 0.0))
    norm = np.linalg.norm(side_tn, axis=1, keepdims=True)
    side_tn = np.where(norm > 0.0, side_tn / np.maximum(norm, 1e-300), -tn[verts])
    origin = x[stair[verts]]
    new_rows = len(stair) + np.arange(len(verts))
    split = pillow.copy()
    split[f_idx, 4 + c_idx] = n + new_rows[inv]
    touched = np.zeros(len(stair), dtype=bool)
    touched[verts] = True
    cell_rows = np.flatnonzero(touched[rows].any(axis=1))

    def worst_of(t, cells):  # per outer vertex, its smallest quality over ``cells`` (rows of cell_rows)
        worst = np.full(len(t), np.inf)
        cq = cell_quality(np.concatenate([x, t]), cells, h)
        for c in range(4):
            np.minimum.at(worst, cells[:, 4 + c] - n, cq)
        return worst

    worst_old = worst_of(target, pillow[cell_rows])[verts]
    best_t, worst_new = np.zeros((len(verts), 3)), np.full(len(verts), -np.inf)
    for direction in (side_n, -tn[verts], side_tn):
        t_hit = q_in.rays(origin, direction, 3.0 * h)
        cand = origin + t_hit[:, None] * direction
        w = worst_of(np.concatenate([target, cand]), split[cell_rows])
        w = np.where(t_hit < 3.0 * h, np.minimum(w[new_rows], w[verts]), -np.inf)  # both sides' cells
        better = w > worst_new
        best_t[better], worst_new[better] = cand[better], w[better]
    ok = np.isfinite(worst_new) & ((worst_new > worst_old) | (worst_new >= RELAX_FLOOR))
    renumber = np.full(len(verts), -1)
    renumber[ok] = n + len(stair) + np.arange(int(ok.sum()))
    use = ok[inv]
    pillow = pillow.copy()
    pillow[f_idx[use], 4 + c_idx[use]] = renumber[inv[use]]
    return (np.concatenate([stair, stair[verts[ok]]]), np.concatenate([target, best_t[ok]]), pillow,
            np.concatenate([on_crease, np.zeros(int(ok.sum()), dtype=bool)]), int(ok.sum()))


# -- the builder ---------------------------------------------------------------------
def body_from_surface(
    surface: Surface,
    spacing: float,
    material: Material,
    *,
    layers: Sequence[tuple[float, Material]] = (),
    shell_layers: int = 0,
    regions: dict[str, Region] | None = None,
    pocket: Callable[[np.ndarray], np.ndarray] | None = None,
    quality: float = 1e-3,
    embed: bool = True,
    creases: bool = True,
    name: str = "mesh",
    device=None,
    neighbourhood: int = DEFAULT_NEIGHBOURHOOD,
) -> Body:
    """A body of cubic cells filling a closed surface, its outer vertices on the surface.

    surface: a ``voxcol.mesh_input.Surface`` [m]
    spacing: lattice spacing h [m]; refused (MeshError) when the surface's thinnest
        part (``thinnest_part``) is less than 2 h
    material: the body's Material (below any layers)
    layers: (thickness [m], Material) from the outer surface in (skin, then ...): a cell
        whose centre lies less deep than a layer's lower bound gets that layer
    shell_layers: 0 for a solid; n > 0 keeps only the cells whose centre lies less than
        (n + SHELL_EXTRA) h below the surface: a closed shell round a cavity (``inner_surface_triangles_np``)
    regions: {set name: Region}: vertex sets by position (after the surface fit)
    pocket: a function of points (N, 3) [m] -> bool (N,): cells with a corner where it
        is True are cut out (the cavity another body lies in)
    quality: the guard's smallest corner Jacobian / Kuhn volume as a fraction of a
        regular cell's (0 < quality < 1)
    embed: attach ``body.imported_surface`` (the input, embedded; for the USD)
    creases: snap outer vertices onto the surface's creases (``feature_lines``,
        ``_fit_creases``) and split outer faces along them (``_choose_diagonals``);
        then the rim fit's sliding pass (``RIM_SLIDES``); False builds as before all three
        (for comparison)

    vertex_sets: "surface" (outer boundary), "inner" (a shell's cavity wall), "pocket"
    (the pocket's wall), and one per region. ``body.mesh_report`` holds the measures.
    """
    import warp as wp

    name = _check_common(name, neighbourhood, device)
    _check_material(f"{name}: material", material)
    if not isinstance(surface, Surface):
        raise ValueError(f"{name}: surface must be a voxcol.mesh_input.Surface, got {surface!r}")
    h = float(spacing)
    if not np.isfinite(h) or h <= 0.0:
        raise ValueError(f"{name}: spacing must be a positive number, got {spacing!r}")
    if not 0.0 < quality < 1.0:
        raise ValueError(f"{name}: quality must be in (0, 1), got {quality!r}")
    mats = [(_checks.positive(f"{name}: layers[{i}] thickness", t), _check_material(f"{name}: layers[{i}] material", m))
            for i, (t, m) in enumerate(layers)]
    if isinstance(shell_layers, bool) or not isinstance(shell_layers, (int, np.integer)) or shell_layers < 0:
        raise ValueError(f"{name}: shell_layers must be a non-negative integer, got {shell_layers!r}")

    q_in = SurfaceQuery(surface.vertices, surface.triangles, device=device)
    thin = thinnest_part(surface, q_in)
    need = 2.0 * h * (shell_layers + 1 if shell_layers else 1)
    if thin < need:
        what = f"a {shell_layers}-cell shell round a cavity needs {need * 1e3:.3g} mm" if shell_layers else \
            "two cells across need 2 h"
        raise MeshError(surface.source, f"spacing {h * 1e3:.4g} mm leaves fewer than two cells across the body's "
                                        f"thinnest part ({thin * 1e3:.3g} mm; {what}): use at most "
                                        f"{thin / (need / h) * 1e3:.3g} mm")

    # The grid: the box with two spare cells each side, centred on the box. A box a whole
    # number of cells across reads a hair above or below it after a shift (the 160 mm mound at
    # 2.5 mm: 64 at the origin, 64.0000000001 moved by 1 m), and the count's parity moved the
    # grid by half a cell: the same scene built another lattice in scanner coordinates.
    lo, hi = surface.vertices.min(axis=0), surface.vertices.max(axis=0)
    counts = np.ceil((hi - lo) / h - 1.0e-6).astype(np.int64) + 4
    origin = 0.5 * (lo + hi) - 0.5 * counts * h
    ni, nj, nk = (int(c) for c in counts)
    if ni * nj * nk > 4_000_000:
        raise MeshError(surface.source, f"spacing {h * 1e3:.4g} mm makes {ni} x {nj} x {nk} cells over the body's box: "
                                        "too many (coarsen the spacing)")
    zz, yy, xx = np.meshgrid(np.arange(nk + 1), np.arange(nj + 1), np.arange(ni + 1), indexing="ij")
    grid = origin + h * np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1).astype(np.float64)
    cells_all = _grid_cells((ni, nj, nk))
    depth_g = _grid_depths(q_in, grid, (ni, nj, nk), h)
    # The core: cells whose every corner lies DEEP inside, so that the layer of cells
    # between it and the surface (the pillow) is nowhere thinner than DEEP.
    labels = np.where((depth_g[cells_all] >= DEEP * h).all(axis=1), KEPT, OUTSIDE).reshape(nk, nj, ni)
    thin_cells = _thin_cells(q_in, grid, depth_g, labels, cells_all, h)
    labels[thin_cells] = KEPT

    pocket_cells = 0
    if pocket is not None:
        in_pocket = np.asarray(pocket(grid), dtype=bool)
        cut = in_pocket[cells_all].any(axis=1).reshape(nk, nj, ni) & (labels == KEPT)
        labels[cut] = POCKET
        pocket_cells = int(cut.sum())
    if shell_layers:
        depth_c = q_in.distance(grid[cells_all[:, 0]] + 0.5 * h).reshape(nk, nj, ni)  # of each cell's centre
        labels[(labels == KEPT) & (depth_c >= (shell_layers + SHELL_EXTRA) * h)] = CAVITY
        # A cavity cell touching the outside (or the pocket) by a face, edge or corner
        # would open the shell there or pinch it to nothing: it becomes shell.
        labels[(labels == CAVITY) & _touching((labels == OUTSIDE) | (labels == POCKET), outside=True)] = KEPT
    may_add = (depth_g[cells_all] > 0.05 * h).all(axis=1).reshape(labels.shape)
    # By depth only without a pocket: next to one it changed planning_teardrop's tissue by 3 cells and moved its
    # figures (projection change 12.13 -> 11.42 mm, largest skin stretch 1.971 -> 1.686), not yet weighed there
    by_depth = depth_g[cells_all].min(axis=1).reshape(labels.shape) if pocket is None else None
    dropped = _make_manifold(labels, may_add, by_depth)
    dropped += _keep_largest(labels, surface.source, h)
    # A thin part's cell whose corners the guard keeps from moving in keeps them where it left
    # them (above RELAX_FLOOR); its pillow cells fold and are left out where they must. Dropping
    # it instead (4 rounds, until 5d7ecd3) made the manifold repair after each drop take out its
    # neighbours too, and the bunny's ears lost cells whose corners all lay 0.2 h deep (34 at
    # 2.5 mm, 10 of them 0.5 h deep): holes in a one-cell-thin core, whose walls' pillow faces
    # spanned the sheet from flank to flank (its worst body sample, 1.65 h); kept, 95 -> 57
    # cells left out at 2.5 mm and 90 -> 33 at 2 mm, with the split's odd corners and the
    # smoothing's miss guard.
    start = _thin_corners_in(q_in, grid, depth_g, labels, thin_cells, cells_all, h)

    # The pillow: each outer face of the core extruded to the surface, its corners to
    # the surface (one new vertex per core vertex, so neighbouring pillow cells share
    # their sides). Where a pillow cell would still come out worse than ``quality``,
    # the core cell under it is taken out (the pillow there then starts deeper, which
    # is what a tight curve needs) and the pillow made again; what remains bad after
    # that the guard pulls back towards the core.
    eroded = 0
    near_pocket = _touching(labels == POCKET, outside=False).ravel()
    for _ in range(POCKET_REACH - 1):
        near_pocket = _touching(near_pocket.reshape(labels.shape), outside=False).ravel()
    for erosion in range(EROSION_ROUNDS + 1):
        quads, owner = _core_faces(labels, cells_all)
        kept = np.flatnonzero(labels.ravel() == KEPT)
        core = cells_all[kept]
        q = quads[OUTSIDE]
        stair = np.unique(q)
        slot = np.full(len(grid), -1, dtype=np.int64)
        slot[stair] = len(grid) + np.arange(len(stair))
        target = _surface_targets(q_in, start, q, stair, h)
        inner = q[:, [0, 1, 3, 2]]  # bit order: (q0, q1, q3, q2) inside, then their targets
        pillow = np.concatenate([inner, slot[inner]], axis=1)
        cells = np.concatenate([core, pillow])
        held = np.zeros(len(grid), dtype=bool)
        held[quads[CAVITY]] = held[quads[POCKET]] = True
        positions, target = _relax_pillow(q_in, start, q, stair, core, pillow, target, h, RELAX_FLOOR, held)
        vertices = np.concatenate([positions, target])
        bad = (cell_quality(vertices, pillow, h) < ERODE_BELOW) & near_pocket[owner]
        if not bad.any() or erosion == EROSION_ROUNDS:
            break
        flat = labels.reshape(-1)
        flat[owner[bad]] = OUTSIDE
        eroded += int(bad.sum()) + _make_manifold(labels, np.zeros(labels.shape, dtype=bool))
        if not (labels == KEPT).any():
            raise MeshError(surface.source, f"spacing {h * 1e3:.4g} mm is too coarse for this surface: no core left")
    ijk = np.rint((grid[stair] - grid[0]) / h).astype(np.int64)
    target = _fit_rims(q_in, positions, q, stair, pillow, target, h, ijk)
    on_crease = np.zeros(len(stair), dtype=bool)  # outer vertices snapped onto a crease
    if creases:
        chains, corners = feature_lines(surface.vertices, surface.triangles, min_length=CREASE_MIN_LENGTH * h)
        target, on_crease = _fit_creases(q_in, positions, q, stair, pillow, target, h, ijk, chains, corners)
    if creases and RIM_SLIDES:  # the chords left across fillets and between the snapped crease vertices
        poor = np.zeros(len(stair), dtype=bool)
        if SLIDE_HOLD_BELOW > 0.0:
            bad_cells = cell_quality(np.concatenate([positions, target]), pillow, h) < SLIDE_HOLD_BELOW
            poor[pillow[bad_cells][:, 4:].ravel() - len(grid)] = True
        free = np.ones(len(stair), dtype=bool)
        for again in range(1 + CREASES_AGAIN):
            if again:  # the slides made room: the corners and samples the guard refused before
                target, snapped = _fit_creases(q_in, positions, q, stair, pillow, target, h, ijk, chains, corners)
                new = snapped & ~on_crease
                if not new.any():
                    break
                on_crease |= new
                free = _grow(new, _outer_face_graph(len(grid), q, stair)[2], AGAIN_RINGS)  # slides round those only
            target = _fit_rims(q_in, positions, q, stair, pillow, target, h, ijk, slides=RIM_SLIDES,
                               held=poor | ~free, sweeps=SLIDE_SWEEPS, snapped=on_crease)
    if creases and RIM_SLIDES and PAIRED_SWEEPS:  # faces still beyond the bar: corners moved with their inner vertices
        _, rows, _, against, serves_own = _two_sided(q_in, positions, stair, pillow, target)
        fixed = np.zeros(len(stair), dtype=bool)  # those _split_two_sided splits: the core is one cell thin there
        fixed[rows[against & serves_own[rows]]] = True
        positions, target = _fit_rims_paired(q_in, positions, q, stair, core, pillow, target, h, held, fixed,
                                             PAIRED_SWEEPS)
        vertices = np.concatenate([positions, target])
    split = 0
    if SPLIT_TWO_SIDED:
        stair, target, pillow, on_crease, split = _split_two_sided(q_in, positions, stair, pillow, target, h,
                                                                   on_crease)
        vertices = np.concatenate([positions, target])
    alpha = np.ones(len(stair))
    vertices[len(grid):] = target
    # A pillow cell folded with its corners on the surface (54 of the bunny's 56 have a corner
    # where the core's outer faces point against their mean: the core is one cell thin there,
    # and one pillow corner cannot serve both sides) stays folded when they are pulled back,
    # and pulling them back spread the damage to its neighbours: of the bunny's 352 cells left out at 2.5 mm, 290 had been
    # above 0.02 before the guard pulled them into slivers. It is left out as it is, except
    # within POCKET_REACH + 1 cells of a pocket (where its wall meets the surface: all 16 of
    # planning_teardrop's tissue's folded cells lie within 3): the pulled-back neighbours
    # went there too, and keeping them left a cell of 0.039 of the median (0.201) and the
    # largest skin stretch at 2.63 (1.97).
    by_pocket = _touching(near_pocket.reshape(labels.shape), outside=False).ravel()[owner]
    hopeless = (cell_quality(vertices, pillow, h) <= 0.0) & ~by_pocket
    for _ in range(30):  # the quality guard: pull a bad pillow cell's outer corners back halfway
        vertices[len(grid):] = positions[stair] + alpha[:, None] * (target - positions[stair])
        bad = (cell_quality(vertices, pillow, h) < quality) & ~hopeless  # the core's cells are held above RELAX_FLOOR
        if not bad.any():
            break
        s = pillow[bad][:, 4:].ravel() - len(grid)
        s = np.unique(s[s >= 0])
        alpha[s] = np.maximum(0.5 * alpha[s], 0.5 ** 8)
    held_back = int((alpha < 1.0).sum())
    # A pillow cell still folded (where the surface comes back within a few cells of
    # itself, or meets the pocket) goes: the core face under it becomes surface there.
    final_quality = np.r_[cell_quality(vertices, core, h), cell_quality(vertices, pillow, h)]
    folded = final_quality <= 0.0
    # A sliver (a pillow cell flattened to a few per cent of a cube) is light and stiff:
    # it would bound the step and blow an implicit run up; it goes with the folded ones.
    folded_pillow = final_quality[len(core):] < KEEP_ABOVE
    if folded[:len(core)].any() or folded_pillow.sum() > max(8, 0.05 * len(q)):
        folded = folded | np.r_[np.zeros(len(core), dtype=bool), folded_pillow]
        raise MeshError(surface.source, f"spacing {h * 1e3:.4g} mm is too coarse for this surface: {int(folded.sum())} "
                                        f"cells fold or flatten where it comes within a few cells of itself (thinnest part "
                                        f"{thin * 1e3:.3g} mm); use a finer spacing")
    if folded_pillow.any():
        keep_pillow = ~folded_pillow
        cells = np.concatenate([core, pillow[keep_pillow]])
        q = q[keep_pillow]
    outer = len(grid) + np.arange(len(stair))

    # Layers by the depth of each cell's centre below the outer surface.
    depth_now = q_in.distance(vertices[cells].mean(axis=1))
    materials = [m for _, m in mats] + [material]
    cell_materials = np.full(len(cells), len(mats), dtype=np.int64)
    bounds = np.cumsum([t for t, _ in mats]) if mats else np.zeros(0)
    for i in reversed(range(len(mats))):
        cell_materials[depth_now < bounds[i]] = i

    vertex_sets = {"surface": outer, "inner": np.unique(quads[CAVITY]), "pocket": np.unique(quads[POCKET])}
    used = np.unique(cells)
    for set_name, region in (regions or {}).items():
        vertex_sets[set_name] = used[region.contains(vertices[used])]
    body = _build(vertices, cells, materials, cell_materials, vertex_sets=vertex_sets, spacing=h, name=name,
                  device=device, neighbourhood=neighbourhood)
    new_index = np.full(len(vertices), -1, dtype=np.int64)
    new_index[body.original_index] = np.arange(len(body.original_index))
    x_body = vertices[body.original_index]  # float64, body numbering

    def tris_of(q, swap=None):
        if swap is None or not swap.any():
            return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        return np.concatenate([np.where(swap[:, None], q[:, [0, 1, 3]], q[:, [0, 1, 2]]),
                               np.where(swap[:, None], q[:, [1, 2, 3]], q[:, [0, 2, 3]])])

    cavity_volume = 0.0
    if shell_layers:
        cavity = np.ascontiguousarray(new_index[tris_of(quads[CAVITY])][:, ::-1]).astype(np.int32)
        body.inner_surface_triangles_np = cavity
        body.inner_surface_triangles = wp.array(cavity, dtype=wp.int32, device=body.device)
        body.shell_thickness = (shell_layers + SHELL_EXTRA) * h  # the depth the shell keeps cells to [m]
        cavity_volume = signed_volume(x_body - q_in.reference, cavity)
    # the pillow's outer faces, outward (from the pillow, not slot[q]: a split vertex has a second outer vertex)
    outer_quads = (pillow[keep_pillow] if folded_pillow.any() else pillow)[:, [4, 5, 7, 6]]
    # Each outer face's diagonal: along a crease or a fillet where the default one cuts across it.
    swap = _choose_diagonals(q_in, vertices, outer_quads, h, on_crease[outer_quads - len(grid)].any(axis=1)) \
        if creases else np.zeros(len(q), dtype=bool)
    if swap.any():
        _split_along_13(body, new_index[outer_quads[swap]])
    quad_cell_row = len(core) + np.arange(len(q))  # row in ``cells`` of each outer face's pillow cell
    # The measures.
    vol = hex_volumes(x_body - q_in.reference, body.cells_np)
    inverted = int(((vol <= 0.0) | (cell_quality(x_body, body.cells_np, h) <= 0.0)).sum())
    outer_tris = new_index[tris_of(outer_quads, swap)]
    lattice_query = SurfaceQuery(x_body, outer_tris, device=device, winding=False)
    body_samples = _sample_triangles(x_body, outer_tris)
    mesh_samples = _sample_triangles(surface.vertices, surface.triangles)
    if pocket is not None:
        mesh_samples = mesh_samples[~np.asarray(pocket(mesh_samples), dtype=bool)]
    body_off, mesh_off = q_in.distance(body_samples), lattice_query.distance(mesh_samples)
    worst_at = body_samples[body_off.argmax()] if body_off.max() >= mesh_off.max() else mesh_samples[mesh_off.argmax()]
    report = MeshReport(
        source=surface.source, spacing=h, cells=len(cells), volume_mesh=surface.volume,
        volume_lattice=float(vol.sum()) + cavity_volume,
        hausdorff_body_to_mesh=float(body_off.max()), hausdorff_mesh_to_body=float(mesh_off.max()),
        min_cell_volume=float(vol.min()), median_cell_volume=float(np.median(vol)), inverted_cells=inverted,
        vertices_moved=int((alpha > 0.0).sum()), vertices_held_back=held_back, thinnest=thin,
        cells_dropped=dropped, cells_eroded=eroded, pillow_cells_removed=int(folded_pillow.sum()),
        outer_vertices_split=split, pocket_cells=pocket_cells, hausdorff_at=tuple(float(c) for c in worst_at),
    )
    if pocket is not None:
        report.notes.append(f"the pocket took {pocket_cells} cells ({pocket_cells * h ** 3 * 1e6:.1f} ml of grid) out of "
                            "the volume; the Hausdorff distance leaves out the input surface inside the pocket")
    if dropped:
        report.notes.append(f"{dropped} cells in pieces joined to the body by no face were left out")
    body.mesh_report = report
    body.mesh_source = surface.source
    body.outer_surface_triangles_np = outer_tris.astype(np.int32)

    if embed:
        # Each imported vertex in the cell of the lattice surface triangle closest to it.
        tri_row = np.concatenate([quad_cell_row, quad_cell_row])  # pillow cell of each outer triangle
        closest_l, face_l, bary_l, _ = lattice_query.query(surface.vertices)
        rows = tri_row[face_l]
        corners = body.cells_np[rows].astype(np.int64)
        weights, offsets = _trilinear(surface.vertices, x_body[corners])
        residual = np.linalg.norm(offsets, axis=1)
        # 1 nm: below the USD file's float32 at a body's coordinates, so a vertex Newton reached keeps its weights only
        outside = residual > 1.0e-9
        offsets[~outside] = 0.0
        tri_v = outer_tris[face_l]
        # wp.mesh_eval_position: p = u a + v b + (1 - u - v) c
        tri_w = np.stack([bary_l[:, 0], bary_l[:, 1], 1.0 - bary_l[:, 0] - bary_l[:, 1]], axis=1)
        body.imported_surface = ImportedSurface(surface.vertices, surface.triangles, corners, weights, tri_v, tri_w,
                                                surface.source,
                                                fit_distance=np.linalg.norm(surface.vertices - closest_l, axis=1),
                                                rest_offsets=offsets)
        if outside.any():
            report.notes.append(f"{outside.sum()} of {len(outside)} imported vertices lie more than half a cell outside "
                                f"their cells (up to {residual.max() * 1e3:.3g} mm) and follow them at their rest offsets")
    return body


def body_from_arrays(vertices, triangles, spacing: float, material: Material, *, repair: bool = False,
                     transform: dict | None = None, **kw) -> Body:
    """``body_from_surface`` of vertices (V, 3) [m] and triangles (T, 3) given from Python
    (``transform``: the keywords of ``voxcol.mesh_input.transform_points``)."""
    from .mesh_input import surface_from_arrays

    surface = surface_from_arrays(vertices, triangles, name=kw.get("name", "arrays"), repair=repair, **(transform or {}))
    return body_from_surface(surface, spacing, material, **kw)
