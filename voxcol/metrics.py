"""Per-frame measurements of a run: contacts, penetration, forces, volume, displacement.

Penetration is judged independently of the voxel grid: a B-vertex is inside A when
A's closed surface winds around it (generalised winding number, ``wp.Mesh``), and
its depth is its distance to that surface.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .body import Body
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
    """B's surface vertices inside A's closed surface, by winding number."""

    def __init__(self, body_a: Body, body_b: Body):
        self.body_a, self.body_b = body_a, body_b
        tris = outer_triangles(body_a).astype(np.int32)
        self.mesh = wp.Mesh(points=body_a.positions, indices=wp.array(tris.ravel(), dtype=wp.int32,
                            device=body_a.device), support_winding_number=True)
        self.indices = body_b.surface_vertices
        self.depth = wp.zeros(self.indices.shape[0], dtype=float, device=body_b.device)
        lo, hi = body_a.bounds()
        self.max_distance = float(4.0 * np.linalg.norm(hi - lo) + 1.0)

    def measure(self) -> tuple[int, float, float]:
        """(vertices inside, their fraction of B's surface, deepest [m])."""
        self.mesh.refit()
        wp.launch(metric_kernels.penetration_by_winding_number, dim=self.indices.shape[0],
                  inputs=[self.mesh.id, self.indices, self.body_b.positions, self.max_distance],
                  outputs=[self.depth], device=self.body_b.device)
        d = self.depth.numpy()
        inside = int(np.count_nonzero(d > 0.0))
        return inside, inside / max(1, len(d)), float(d.max()) if len(d) else 0.0


def max_displacement(body: Body) -> float:
    """Largest |x - x_rest| [m] over the body."""
    u = body.positions.numpy() - body.rest_positions.numpy()
    return float(np.sqrt((u * u).sum(axis=1).max()))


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
