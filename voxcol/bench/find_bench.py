"""Benchmark of the finders: ContactFinder against a wp.HashGrid two-pass extraction, and
TriangleContactFinder against brute force and a wp.Mesh closest-point query.

Pairs: N uniform random points per side in the unit cube, radius the mean spacing
(1/N)^(1/3). Timed: ``find_contacts`` (numpy in, sorted numpy rows out, everything
allocated anew), ``ContactFinder.find`` (warm, Warp arrays in, sorted device rows out),
and the peer: ``wp.HashGrid.build`` on A plus a count kernel over B, ``array_scan`` and a
write kernel into exact slots (device rows grouped by B point, unsorted within one, in
the hash grid's visit order; its buffers allocated once). All must give the same set.

Triangles: a slab lattice's surface and points scattered within twice the band of its
top. Timed: ``TriangleContactFinder.find`` (all (point, triangle) within the band),
brute force (every point against every triangle, the same rows) and wp.Mesh (a BVH
refit plus ``mesh_query_point_no_sign`` within the band: one nearest triangle per point,
a smaller answer). Nearest distances must agree.

Each median of ``repeats`` warm runs, bracketed by ``wp.synchronize()``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..collision.finder import ContactFinder, TriangleContactFinder
from ..collision.find import find_contacts
from ..kernels import geometry as geometry_kernels
from .collision import _median_ms

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _hash_pass(grid: wp.uint64, points_a: wp.array(dtype=wp.vec3), points_b: wp.array(dtype=wp.vec3), radius: float,
               write: int, counts: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
               pairs: wp.array(dtype=wp.vec2i), distance: wp.array(dtype=float)):
    t = wp.tid()
    x = points_b[t]
    r2 = radius * radius
    query = wp.hash_grid_query(grid, x, radius)
    ia = int(0)
    n = int(0)
    base = int(0)
    if write != 0:
        base = first[t]
    while wp.hash_grid_query_next(query, ia):
        d2 = wp.length_sq(x - points_a[ia])
        if d2 < r2:
            if write != 0:
                pairs[base + n] = wp.vec2i(ia, t)
                distance[base + n] = wp.sqrt(d2)
            n += 1
    if write == 0:
        counts[t] = n


class _HashPeer:
    """wp.HashGrid build + count pass + scan + write pass, buffers allocated once."""

    def __init__(self, points_a, points_b, radius, dim, device):
        self.a, self.b, self.r, self.device = points_a, points_b, radius, device
        self.grid = wp.HashGrid(dim, dim, dim, device=device)
        n = points_b.shape[0]
        self.counts = wp.zeros(n + 1, dtype=wp.int32, device=device)
        self.first = wp.zeros(n + 1, dtype=wp.int32, device=device)
        self.pairs = wp.zeros(1, dtype=wp.vec2i, device=device)
        self.distance = wp.zeros(1, dtype=float, device=device)
        self.total = 0

    def __call__(self):
        n, d = self.b.shape[0], self.device
        self.grid.build(self.a, self.r)
        args = [self.grid.id, self.a, self.b, self.r]
        wp.launch(_hash_pass, dim=n, device=d, inputs=args + [0, self.counts, self.first, self.pairs, self.distance])
        wp.utils.array_scan(self.counts, self.first, inclusive=False)
        self.total = int(self.first[n:].numpy()[0])
        if self.total > self.pairs.shape[0]:
            self.pairs = wp.zeros(self.total, dtype=wp.vec2i, device=d)
            self.distance = wp.zeros(self.total, dtype=float, device=d)
        wp.launch(_hash_pass, dim=n, device=d, inputs=args + [1, self.counts, self.first, self.pairs, self.distance])

    def rows(self) -> np.ndarray:
        p = self.pairs.numpy()[: self.total].astype(np.int64)
        return p[np.lexsort((p[:, 1], p[:, 0]))]


def bench_pairs(n: int = 100_000, repeats: int = 5, device="cpu", hash_dims=(64, 128, 256)) -> dict:
    device = wp.get_device(device)
    rng = np.random.default_rng(12)
    a_np = rng.random((n, 3)).astype(np.float32)
    b_np = rng.random((n, 3)).astype(np.float32)
    r = float(n ** (-1.0 / 3.0))  # the mean spacing of n points in the unit cube
    wa = wp.array(a_np, dtype=wp.vec3, device=device)
    wb = wp.array(b_np, dtype=wp.vec3, device=device)
    row = {"n": n, "radius": r}
    out = {}

    def one_shot():
        out["find_contacts"] = find_contacts(a_np, b_np, r, device=device)

    row["find_contacts"] = _median_ms(one_shot, repeats)
    finder = ContactFinder(r, device=device)
    row["finder"] = _median_ms(lambda: finder.find(wa, wb), repeats)
    mine = finder.find(wa, wb, as_numpy=True)[0]
    best = None
    for dim in hash_dims:
        peer = _HashPeer(wa, wb, r, dim, device)
        ms = _median_ms(peer, repeats)
        if best is None or ms < best[0]:
            best = (ms, dim, peer.rows())
    row["hashgrid"], row["hash_dim"], theirs = best
    row["pairs"] = len(mine)
    row["same"] = bool(np.array_equal(mine, out["find_contacts"]) and np.array_equal(mine, theirs))
    return row


@wp.kernel
def _brute_triangles(points: wp.array(dtype=wp.vec3), vertices: wp.array(dtype=wp.vec3),
                     triangles: wp.array(dtype=wp.int32, ndim=2), band: float, write: int,
                     counts: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                     pairs: wp.array(dtype=wp.vec2i), distance: wp.array(dtype=float)):
    t = wp.tid()
    x = points[t]
    n = int(0)
    base = int(0)
    if write != 0:
        base = first[t]
    for k in range(triangles.shape[0]):
        d = wp.sqrt(geometry_kernels.triangle_distance_sq(x, vertices[triangles[k, 0]], vertices[triangles[k, 1]],
                                                          vertices[triangles[k, 2]]))
        if d < band:
            if write != 0:
                pairs[base + n] = wp.vec2i(t, k)
                distance[base + n] = d
            n += 1
    if write == 0:
        counts[t] = n


@wp.kernel
def _mesh_nearest(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), band: float, face: wp.array(dtype=wp.int32),
                  distance: wp.array(dtype=float)):
    t = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[t], band)
    face[t] = -1
    distance[t] = -1.0
    if q.result:
        d = wp.length(points[t] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if d < band:
            face[t] = q.face
            distance[t] = d


def bench_triangles(num_points: int = 20_000, repeats: int = 5, device="cpu", spacing: float = 0.0025) -> dict:
    from .. import lattice
    from ..materials import Material

    device = wp.get_device(device)
    body = lattice.slab((0.1, 0.1, 0.03), spacing, Material(), device=device)
    x = body.positions_np().astype(np.float32)
    tris = body.surface_triangles_np.astype(np.int32)
    band = 0.5 * spacing
    rng = np.random.default_rng(13)
    p = np.column_stack([rng.uniform(-0.05, 0.05, (num_points, 2)), rng.uniform(-2 * band, 2 * band, num_points)])
    points = wp.array(p.astype(np.float32), dtype=wp.vec3, device=device)
    verts = wp.array(x, dtype=wp.vec3, device=device)
    tri = wp.array(tris, dtype=wp.int32, device=device)
    row = {"points": num_points, "triangles": len(tris), "band": band}

    finder = TriangleContactFinder(band, device=device)
    row["finder"] = _median_ms(lambda: finder.find(points, verts, tri), repeats)
    rows, dist = finder.find(points, verts, tri, as_numpy=True)

    counts = wp.zeros(num_points + 1, dtype=wp.int32, device=device)
    first = wp.zeros(num_points + 1, dtype=wp.int32, device=device)
    brute = {}

    def run_brute():
        args = [points, verts, tri, band]
        wp.launch(_brute_triangles, dim=num_points, device=device, inputs=args + [0, counts, first, None, None])
        wp.utils.array_scan(counts, first, inclusive=False)
        total = int(first[num_points:].numpy()[0])
        brute["pairs"] = wp.zeros(max(total, 1), dtype=wp.vec2i, device=device)
        brute["distance"] = wp.zeros(max(total, 1), dtype=float, device=device)
        brute["total"] = total
        wp.launch(_brute_triangles, dim=num_points, device=device,
                  inputs=args + [1, counts, first, brute["pairs"], brute["distance"]])

    row["brute"] = _median_ms(run_brute, max(1, min(repeats, 3)))
    b_rows = brute["pairs"].numpy()[: brute["total"]].astype(np.int64)

    mesh = wp.Mesh(points=verts, indices=wp.array(tris.ravel(), dtype=wp.int32, device=device))
    face = wp.zeros(num_points, dtype=wp.int32, device=device)
    near = wp.zeros(num_points, dtype=float, device=device)

    def run_mesh():
        mesh.refit()
        wp.launch(_mesh_nearest, dim=num_points, inputs=[mesh.id, points, band, face, near], device=device)

    row["mesh"] = _median_ms(run_mesh, repeats)
    have = np.full(num_points, -1.0)
    if len(rows):
        best = np.full(num_points, np.inf)
        np.minimum.at(best, rows[:, 0], dist)
        have = np.where(np.isinf(best), -1.0, best)
    mesh_d = near.numpy().astype(np.float64)
    row["rows"] = len(rows)
    # the nearest distance agrees with the BVH's to float32 rounding (measured < 1e-9 m)
    row["same"] = bool(np.array_equal(rows, b_rows) and np.allclose(have, mesh_d, rtol=1e-4, atol=1e-8))
    return row


def run(n: int = 100_000, repeats: int = 5, device="cpu", out=print) -> tuple[dict, dict]:
    """Both benchmarks, printed through ``out``; returns their rows."""
    p = bench_pairs(n, repeats, device)
    t = bench_triangles(repeats=repeats, device=device)
    out(f"find_contacts at {p['n']} uniform points per side, radius {p['radius']:.4g} m (the mean spacing), "
        f"{p['pairs']} pairs, median of {repeats} [ms]:")
    out(f"  find_contacts (numpy in, sorted rows out) {p['find_contacts']:9.2f}   ContactFinder.find (warm, device) "
        f"{p['finder']:9.2f}   wp.HashGrid two-pass (dim {p['hash_dim']}) {p['hashgrid']:9.2f}")
    out(f"  hashgrid / find_contacts {p['hashgrid'] / p['find_contacts']:5.2f}   hashgrid / finder "
        f"{p['hashgrid'] / p['finder']:5.2f}   same pairs {p['same']}")
    out(f"vertex-triangle: {t['points']} points, {t['triangles']} triangles, band {t['band']:.4g} m, "
        f"{t['rows']} rows [ms]:")
    out(f"  TriangleContactFinder {t['finder']:9.2f}   brute force {t['brute']:9.2f}   wp.Mesh refit + closest point "
        f"{t['mesh']:9.2f}   brute/finder {t['brute'] / t['finder']:7.1f}   mesh/finder {t['mesh'] / t['finder']:5.2f}"
        f"   agree {t['same']}")
    return p, t
