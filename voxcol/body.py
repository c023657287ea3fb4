"""Body: one mass-spring lattice held as Warp arrays on a device."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import warp as wp

from . import _checks
from .hexmesh import boundary_triangles, cell_springs, hex_volumes, kuhn_volumes, lumped_masses, vertex_order
from .kernels import springs as spring_kernels
from .kernels.cells import KUHN_TETS
from .materials import CELL_COEFFICIENTS, DEFAULT_NEIGHBOURHOOD, Material


def signed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Volume [m^3] enclosed by a closed triangle surface (divergence theorem).

    Positive when the triangles are oriented outward (counter-clockwise seen from
    outside).
    """
    p = np.asarray(points, dtype=np.float64)[np.asarray(triangles)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def reference_point(points: np.ndarray, step: float | None = None) -> np.ndarray:
    """A reference point [m] (float64, (3,)) near ``points`` [m]: the centre of their
    box rounded to a multiple of ``step`` [m], by default the power of two at or above
    the box's largest extent (1 m for a single point). Within the box plus ``step``/2
    of every point, so their offsets from it are no larger than the body (the default)
    or the scene; with few significant bits, so points moved by a multiple of the step
    get their reference moved by exactly that, and points whose box centre lies within
    half a step of the world origin keep the origin (their offsets are then their
    coordinates, bit for bit). The origin for no points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(3)
    lo, hi = p.min(axis=0), p.max(axis=0)
    if step is None:
        extent = float(np.max(hi - lo))
        step = 2.0 ** math.ceil(math.log2(extent)) if extent > 0.0 else 1.0
    return np.round(0.5 * (lo + hi) / step) * step + 0.0  # + 0.0: no -0.0


def kuhn_volume_gradients(vertices: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """dV/dx [m^2] of each cell's Kuhn volume at its 8 corners, (C, 8, 3), the host's
    float64 twin of ``voxcol.kernels.cells.cell_volume_gradient`` (same split)."""
    grad = np.zeros((len(cells), 8, 3))
    for tet in KUHN_TETS:
        p = vertices[cells[:, tet]]
        e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
        g1, g2, g3 = np.cross(e2, e3) / 6, np.cross(e3, e1) / 6, np.cross(e1, e2) / 6
        for local, g in zip(tet[1:], (g1, g2, g3)):
            grad[:, local] += g
        grad[:, tet[0]] -= g1 + g2 + g3
    return grad


class Body:
    """A lattice of vertices joined by springs, with a fixed set and an outward surface.

    All per-vertex and per-spring data are Warp arrays on ``device``:

    positions, velocities, rest_positions: vec3 [m], [m/s], [m]
    masses, inv_masses: [kg], [1/kg] (inv_mass is 0 for fixed and driven vertices)
    forces: vec3 [N], the force accumulator of the current substep
    external_forces: vec3 [N], applied loads that every substep starts from
    springs: a ``voxcol.kernels.springs.Springs`` struct (pairs, rest lengths [m],
        stiffness [N/m], damping [N*s/m], law ids and parameters)
    surface_triangles: int32 (T, 3), outward counter-clockwise
    surface_vertices: int32 (S,), the vertices that lie on the surface, sorted
    The same topology is kept on the host as numpy arrays (``*_np``).

    origin: float64 (3,) [m], the world point the arrays measure from: a vertex's
    world position is ``origin + positions[i]`` (README: coordinates). Float32 keeps
    24 bits, 0.1 um at 1 m, which is a strain of 2e-4 on a 0.5 mm spring: a body
    far from the world origin is stored about a nearby origin instead. It is the
    world origin unless ``from_hex_mesh`` is given one, or a caller that built the
    body about a local centre sets it (``voxcol.scene.build_world``); bodies of one
    simulation share it, so contacts between them need no change of frame.
    """

    def __init__(
        self,
        positions,
        masses,
        spring_pairs,
        rest_lengths,
        stiffness,
        damping,
        surface_triangles,
        *,
        laws=None,
        law_params=None,
        fixed=None,
        velocities=None,
        spacing: float | None = None,
        name: str = "body",
        device=None,
    ):
        x = _checks.array(f"{name}: positions", positions, shape=(None, 3), kind="float")
        n = len(x)
        if n == 0:
            raise ValueError(f"{name}: positions must hold at least one vertex, got 0")
        m = _checks.array(f"{name}: masses", masses, shape=(n,), kind="float")
        if np.any(m <= 0.0):
            raise ValueError(f"{name}: masses must be positive, got {m[m <= 0.0].flat[0]}")
        pairs = _checks.array(f"{name}: spring_pairs", spring_pairs, shape=(None, 2), kind="int")
        ns = len(pairs)
        if ns and (pairs.min() < 0 or pairs.max() >= n):
            raise ValueError(f"{name}: spring_pairs must index vertices 0..{n - 1}, got {pairs.min()}..{pairs.max()}")
        if np.any(pairs[:, 0] == pairs[:, 1]):
            raise ValueError(f"{name}: spring_pairs must join two different vertices")
        rest = _checks.array(f"{name}: rest_lengths", rest_lengths, shape=(ns,), kind="float")
        if np.any(rest <= 0.0):
            raise ValueError(f"{name}: rest_lengths must be positive, got {rest[rest <= 0.0].flat[0]}")
        k = _checks.array(f"{name}: stiffness", stiffness, shape=(ns,), kind="float")
        if np.any(k <= 0.0):
            raise ValueError(f"{name}: stiffness must be positive, got {k[k <= 0.0].flat[0]}")
        c = _checks.array(f"{name}: damping", damping, shape=(ns,), kind="float")
        if np.any(c < 0.0):
            raise ValueError(f"{name}: damping must be non-negative, got {c[c < 0.0].flat[0]}")
        laws = np.zeros(ns, dtype=np.int64) if laws is None else _checks.array(f"{name}: laws", laws, shape=(ns,), kind="int")
        if ns and (laws.min() < 0 or laws.max() > 3):
            raise ValueError(f"{name}: laws must be law ids 0..3, got {laws.min()}..{laws.max()}")
        law_params = (
            np.zeros((ns, 2)) if law_params is None
            else _checks.array(f"{name}: law_params", law_params, shape=(ns, 2), kind="float")
        )
        tris = _checks.array(f"{name}: surface_triangles", surface_triangles, shape=(None, 3), kind="int")
        if len(tris) and (tris.min() < 0 or tris.max() >= n):
            raise ValueError(f"{name}: surface_triangles must index vertices 0..{n - 1}")
        fixed_mask = np.zeros(n, dtype=bool)
        if fixed is not None:
            fixed_mask[self._as_indices(f"{name}: fixed", fixed, n)] = True
        v = np.zeros_like(x) if velocities is None else _checks.array(f"{name}: velocities", velocities, shape=(n, 3), kind="float")
        if spacing is None:
            spacing = float(np.median(rest)) if ns else 1.0
        self.spacing = _checks.positive(f"{name}: spacing", spacing)
        self.name = name
        self.device = wp.get_device(device)

        self.spring_pairs_np = pairs.astype(np.int32)
        self.surface_triangles_np = tris.astype(np.int32)
        self.surface_vertices_np = np.unique(self.surface_triangles_np).astype(np.int32)
        self.masses_np = m
        self.fixed_np = fixed_mask
        self.driven_np = np.zeros(n, dtype=bool)
        self.vertex_sets: dict[str, np.ndarray] = {}
        self.cells = None  # a kernels.cells.Cells struct when some cells carry a volume term
        self.num_volume_cells = 0
        self.cell_stiffness_bound_np = np.zeros(n)
        self.original_index = np.arange(n)
        self.model = None  # the voxcol.model.Model whose arrays this body views, once in a simulation
        self.offset = 0  # its first vertex in the model's global numbering
        self.origin = np.zeros(3)  # [m] world position of the point the arrays measure from

        d = self.device
        self.positions = wp.array(x, dtype=wp.vec3, device=d)
        self.rest_positions = wp.array(x, dtype=wp.vec3, device=d)
        self.velocities = wp.array(v, dtype=wp.vec3, device=d)
        self.forces = wp.zeros(n, dtype=wp.vec3, device=d)
        self.external_forces = wp.zeros(n, dtype=wp.vec3, device=d)
        self.masses = wp.array(m, dtype=float, device=d)
        self.inv_masses = wp.zeros(n, dtype=float, device=d)
        self.surface_triangles = wp.array(self.surface_triangles_np, dtype=wp.int32, device=d)
        self.surface_vertices = wp.array(self.surface_vertices_np, dtype=wp.int32, device=d)
        s = spring_kernels.Springs()
        s.pairs = wp.array(self.spring_pairs_np, dtype=wp.vec2i, device=d)
        s.rest_length = wp.array(rest, dtype=float, device=d)
        s.stiffness = wp.array(k, dtype=float, device=d)
        s.damping = wp.array(c, dtype=float, device=d)
        s.law = wp.array(laws.astype(np.int32), dtype=wp.int32, device=d)
        s.law_params = wp.array(law_params, dtype=wp.vec2, device=d)
        self.springs = s
        # Tangent stiffness at the run's largest strain over k, for the stability bound.
        self.spring_tangent_factor_np = np.ones(ns)
        self._update_inv_masses()

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_hex_mesh(
        cls,
        vertices,
        cells,
        materials: Material | Sequence[Material],
        cell_materials=None,
        *,
        neighbourhood: int = DEFAULT_NEIGHBOURHOOD,
        fixed=None,
        spacing: float | None = None,
        name: str = "body",
        device=None,
        spatial_order: bool = True,
        vertex_sets: dict | None = None,
        origin=None,
    ) -> "Body":
        """Build a body from hexahedral cells by the rule of ``voxcol.materials``.

        vertices: (N, 3) [m]; cells: (C, 8) vertex indices in bit order (corner c at
        (c&1, c>>1&1, c>>2&1) of the cell's parameter cube, right-handed);
        materials: one Material or a list, with ``cell_materials`` (C,) indices into it;
        neighbourhood: 26 (edges, face and body diagonals) or 18 (no body diagonals);
        fixed: vertex indices or a boolean mask (in the given numbering);
        spatial_order: renumber vertices along a Z-order curve so that neighbours in
        space are near in memory. ``Body.original_index`` maps new to given numbers;
        vertex_sets: named vertex index arrays (in the given numbering), kept as
        ``Body.vertex_sets`` in the body's numbering (e.g. "top" for a driver);
        origin: (3,) [m], the world point the body's arrays measure from (default the
        world origin; ``reference_point(vertices)`` is a good one for a body alone,
        bodies of one simulation need the same): ``vertices`` are world coordinates,
        stored as ``vertices - origin``.
        """
        x = _checks.array(f"{name}: vertices", vertices, shape=(None, 3), kind="float")
        if origin is not None:
            origin = _checks.vector3(f"{name}: origin", origin)
            x = x - origin
        cells = _checks.array(f"{name}: cells", cells, shape=(None, 8), kind="int")
        if len(cells) == 0:
            raise ValueError(f"{name}: cells must hold at least one cell, got 0")
        if cells.min() < 0 or cells.max() >= len(x):
            raise ValueError(f"{name}: cells must index vertices 0..{len(x) - 1}, got {cells.min()}..{cells.max()}")
        if neighbourhood not in CELL_COEFFICIENTS:
            raise ValueError(f"{name}: neighbourhood must be 18 or 26, got {neighbourhood!r}")
        mats = [materials] if isinstance(materials, Material) else list(materials)
        if not mats or not all(isinstance(m, Material) for m in mats):
            raise ValueError(f"{name}: materials must be a Material or a list of them, got {materials!r}")
        cm = np.zeros(len(cells), dtype=np.int64) if cell_materials is None else _checks.array(
            f"{name}: cell_materials", cell_materials, shape=(len(cells),), kind="int")
        if cm.min() < 0 or cm.max() >= len(mats):
            raise ValueError(f"{name}: cell_materials must index materials 0..{len(mats) - 1}, got {cm.min()}..{cm.max()}")
        vol = hex_volumes(x, cells)
        if np.any(vol <= 0.0):
            bad = int(np.argmax(vol <= 0.0))
            raise ValueError(f"{name}: cell {bad} is inverted or flat (volume {vol[bad]:.3g} m^3); check the corner order")

        # Renumber (dropping vertices no cell uses), then build in the new numbering.
        h = (spacing if spacing is not None else np.cbrt(np.median(vol))) if spatial_order else None
        order, new_index = vertex_order(x, cells, h)
        cells = new_index[cells]
        x = x[order]
        # Rest lengths and volumes from the values the float32 arrays hold: from the
        # float64 ones the lattice as built would carry their rounding as strain, which
        # grows with the distance from the origin (a 0.5 mm lattice 6 cm from it:
        # forces of 9 % of a vertex's weight; from the stored values 0.1 % anywhere, the
        # kernels' own float32 arithmetic). Masses stay the cells' as given: they load
        # nothing at rest.
        x = x.astype(np.float32).astype(np.float64)
        rest_volumes = kuhn_volumes(x, cells)  # the kernel's volume: a warped cell is at rest at its rest volume
        springs = cell_springs(x, cells, mats, cm, neighbourhood, name)
        density = np.array([m.density for m in mats])[cm]
        masses = lumped_masses(len(x), cells, density * vol)
        tris = boundary_triangles(cells)

        fixed_new = None
        if fixed is not None:
            fi = cls._as_indices(f"{name}: fixed", fixed, len(new_index))
            fixed_new = new_index[fi]
            fixed_new = fixed_new[fixed_new >= 0]
        body = cls(
            x, masses, springs.pairs, springs.rest, springs.stiffness, springs.damping, tris,
            laws=springs.laws, law_params=springs.law_params, fixed=fixed_new,
            spacing=spacing if spacing is not None else float(np.cbrt(np.median(vol))),
            name=name, device=device,
        )
        body.original_index = order
        if origin is not None:
            body.origin = np.asarray(origin, dtype=np.float64) + 0.0
        for set_name, indices in (vertex_sets or {}).items():
            mapped = new_index[cls._as_indices(f"{name}: vertex set {set_name!r}", indices, len(new_index))]
            body.vertex_sets[set_name] = np.sort(mapped[mapped >= 0]).astype(np.int32)
        body.spring_material_np = springs.material
        body.materials = mats
        body.spring_tangent_factor_np = np.array([m.max_tangent_factor() for m in mats])[springs.material]
        volume_modulus = np.array([m.volume_modulus for m in mats])[cm]
        if np.any(volume_modulus > 0.0):
            body.set_cell_volume_terms(cells[volume_modulus > 0.0], rest_volumes[volume_modulus > 0.0],
                                       volume_modulus[volume_modulus > 0.0])
        return body

    def set_cell_volume_terms(self, cells, rest_volumes, moduli):
        """Give hexahedral cells (in this body's numbering) a volume stiffness K [Pa].

        See ``voxcol.kernels.cells``. Also records each vertex's Gershgorin row bound
        of the term's Hessian (K/V0) g g^T at rest, for the stability check.
        """
        from .kernels import cells as cell_kernels

        if self.model is not None:
            raise ValueError(f"{self.name}: cell volume terms must be set before the body joins a simulation")
        cells = np.asarray(cells, dtype=np.int64)
        v0 = np.asarray(rest_volumes, dtype=np.float64)
        k = np.asarray(moduli, dtype=np.float64)
        c = cell_kernels.Cells()
        c.corners = wp.array(cells.astype(np.int32), dtype=wp.int32, device=self.device)
        c.rest_volume = wp.array(v0, dtype=float, device=self.device)
        c.modulus = wp.array(k, dtype=float, device=self.device)
        self.cells = c
        self.num_volume_cells = len(cells)
        grad = kuhn_volume_gradients(self.rest_positions.numpy().astype(np.float64), cells)
        row = (k / v0)[:, None] * np.abs(grad).max(axis=2) * np.abs(grad).sum(axis=(1, 2))[:, None]
        self.cell_stiffness_bound_np = np.bincount(cells.ravel(), weights=row.ravel(), minlength=self.num_vertices)

    @staticmethod
    def _as_indices(name: str, value, n: int) -> np.ndarray:
        a = np.asarray(value)
        if a.dtype == bool:
            if a.shape != (n,):
                raise ValueError(f"{name} mask must have shape ({n},), got {a.shape}")
            return np.flatnonzero(a)
        a = _checks.array(name, a.reshape(-1), shape=(None,), kind="int")
        if len(a) and (a.min() < 0 or a.max() >= n):
            raise ValueError(f"{name} must index vertices 0..{n - 1}, got {a.min()}..{a.max()}")
        return a

    # -- state --------------------------------------------------------------------
    def _update_inv_masses(self):
        w = 1.0 / self.masses_np
        w[self.fixed_np | self.driven_np] = 0.0
        self.inv_masses.assign(w.astype(np.float32))

    def fix(self, indices):
        """Pin vertices (indices or a mask) where they are now."""
        self.fixed_np[self._as_indices(f"{self.name}: fixed", indices, self.num_vertices)] = True
        self._update_inv_masses()

    def mark_driven(self, indices):
        """Hand vertices to a kinematic driver: the integrator no longer moves them."""
        self.driven_np[self._as_indices(f"{self.name}: driven", indices, self.num_vertices)] = True
        self._update_inv_masses()

    @property
    def num_vertices(self) -> int:
        return self.positions.shape[0]

    @property
    def num_springs(self) -> int:
        return self.springs.pairs.shape[0]

    @property
    def total_mass(self) -> float:
        """[kg]"""
        return float(self.masses_np.sum())

    def positions_np(self) -> np.ndarray:
        """Current positions [m] as a float64 numpy copy."""
        return self.positions.numpy().astype(np.float64)

    def surface_volume(self) -> float:
        """Volume [m^3] enclosed by the surface at the current positions."""
        return signed_volume(self.positions.numpy(), self.surface_triangles_np)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lower, upper) [m] of the current positions."""
        x = self.positions.numpy()
        return x.min(axis=0).astype(np.float64), x.max(axis=0).astype(np.float64)

    def __repr__(self) -> str:
        return (f"Body({self.name!r}: {self.num_vertices} vertices, {self.num_springs} springs, "
                f"{len(self.surface_triangles_np)} surface triangles, on {self.device})")
