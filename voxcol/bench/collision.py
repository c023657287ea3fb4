"""Benchmark: VoxelDetector against wp.HashGrid and brute force on the same points.

    python -m voxcol.bench.collision [--sizes 10000 100000 1000000] [--scenes cylinder_press] [--repeats 5]

Uniform cases: two point sets A and B of N points each fill a cube sized so that a B
point has about 8 A points within the radius r (a power of two, so the voxel is
exactly r and the hash cell is r too). Scene cases: the two surfaces of a bundled
scene's collision pair in full contact (see ``bench_scene``). Each method is measured
warm (its structures allocated once, outside the timing) as build + query + pair
output, the median of ``repeats`` runs, bracketed by ``wp.synchronize()``. Every
method writes its pairs through the same atomic-counter output into arrays of the
same capacity, and all must find the same pairs. On the CPU every Warp launch runs
on one thread, so all methods run on one thread.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import warp as wp

from ..collision.detector import VoxelDetector
from ..collision.initializer import grid_shape
from ..collision.voxel_data import VoxelData
from ..kernels import contact_query as query_kernels

wp.set_module_options({"enable_backward": False})

RADIUS = 2.0 ** -6  # [m]
NEIGHBOURS = 8.0


@wp.kernel
def _hash_query(
    grid: wp.uint64,
    points_a: wp.array(dtype=wp.vec3),
    points_b: wp.array(dtype=wp.vec3),
    radius: float,
    contacts: query_kernels.Contacts,
):
    t = wp.tid()
    x = points_b[t]
    r2 = radius * radius
    query = wp.hash_grid_query(grid, x, radius)
    ia = int(0)
    while wp.hash_grid_query_next(query, ia):
        d2 = wp.length_sq(x - points_a[ia])
        if d2 < r2:
            query_kernels.emit_pair(contacts, ia, t, wp.sqrt(d2))


@wp.kernel
def _brute_query(
    points_a: wp.array(dtype=wp.vec3),
    points_b: wp.array(dtype=wp.vec3),
    radius: float,
    contacts: query_kernels.Contacts,
):
    t = wp.tid()
    x = points_b[t]
    r2 = radius * radius
    for ia in range(points_a.shape[0]):
        d2 = wp.length_sq(x - points_a[ia])
        if d2 < r2:
            query_kernels.emit_pair(contacts, ia, t, wp.sqrt(d2))


def _contacts(capacity: int, num_b: int, device) -> query_kernels.Contacts:
    c = query_kernels.Contacts()
    c.pairs = wp.zeros(capacity, dtype=wp.vec2i, device=device)
    c.distance = wp.zeros(capacity, dtype=float, device=device)
    c.count = wp.zeros(1, dtype=wp.int32, device=device)
    c.needed = wp.zeros(1, dtype=wp.int32, device=device)
    c.nearest = wp.zeros(num_b, dtype=wp.int32, device=device)
    c.nearest_distance = wp.zeros(num_b, dtype=float, device=device)
    return c


def _pairs(contacts: query_kernels.Contacts) -> np.ndarray:
    n = int(contacts.count.numpy()[0])
    if n > contacts.pairs.shape[0]:
        raise RuntimeError(f"benchmark capacity {contacts.pairs.shape[0]} overflowed ({n} pairs)")
    p = contacts.pairs.numpy()[:n].astype(np.int64)
    return p[np.lexsort((p[:, 1], p[:, 0]))]


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm: compiles and touches memory
    times = []
    for _ in range(repeats):
        wp.synchronize()
        t0 = time.perf_counter()
        fn()
        wp.synchronize()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _points(n: int, seed: int):
    side = (n * 4.0 / 3.0 * math.pi * RADIUS ** 3 / NEIGHBOURS) ** (1.0 / 3.0)
    rng = np.random.default_rng(seed)
    return (rng.random((n, 3)) * side).astype(np.float32), side


def _compare(label, detector, points_a, points_b, radius, capacity, repeats, device, hash_dims, brute) -> dict:
    """Times ``detector`` (its structures allocated, warm) against wp.HashGrid at each
    of ``hash_dims`` and, if ``brute``, brute force, on the same compact points; every
    method writes pairs (index in points_a, index in points_b); all must agree."""
    n_a, n_b = points_a.shape[0], points_b.shape[0]
    row = {"case": label, "n_a": n_a, "n_b": n_b}
    results = {}
    row["voxel"] = _median_ms(detector, repeats)
    results["voxel"] = detector.pairs_found()

    best = None
    for dim in hash_dims:
        grid = wp.HashGrid(dim, dim, dim, device=device)
        hc = _contacts(capacity, n_b, device)

        def run_hash():
            hc.count.zero_()
            grid.build(points_a, radius)
            wp.launch(_hash_query, dim=n_b, inputs=[grid.id, points_a, points_b, radius, hc], device=device)

        ms = _median_ms(run_hash, repeats)
        if best is None or ms < best[0]:
            best = (ms, dim, _pairs(hc))
    row["hashgrid"], row["hash_dim"], results["hashgrid"] = best

    if brute:
        bc = _contacts(capacity, n_b, device)

        def run_brute():
            bc.count.zero_()
            wp.launch(_brute_query, dim=n_b, inputs=[points_a, points_b, radius, bc], device=device)

        row["brute"] = _median_ms(run_brute, min(repeats, 5))
        results["brute"] = _pairs(bc)

    ref = results["voxel"]
    row["pairs"] = len(ref)
    row["identical"] = all(np.array_equal(ref, p) for p in results.values())
    return row


class _Timed:
    """A VoxelDetector run as the benchmark times it, and its pairs in compact numbering."""

    def __init__(self, detector, positions_a, positions_b, to_compact_a=None, to_compact_b=None):
        self.detector, self.positions_a, self.positions_b = detector, positions_a, positions_b
        self.to_compact_a, self.to_compact_b = to_compact_a, to_compact_b

    def __call__(self):
        self.detector.detect(self.positions_a, self.positions_b)

    def pairs_found(self) -> np.ndarray:
        p = _pairs(self.detector.contacts)
        if self.to_compact_a is not None:
            p = np.stack([self.to_compact_a[p[:, 0]], self.to_compact_b[p[:, 1]]], axis=1)
            p = p[np.lexsort((p[:, 1], p[:, 0]))]
        return p


def bench_size(n: int, repeats: int, device, brute_limit: int = 20_000) -> dict:
    """Times of every method [ms] at ``n`` uniform points, and whether their pairs agree."""
    device = wp.get_device(device)
    a_np, side = _points(n, 1)
    b_np, _ = _points(n, 2)
    points_a = wp.array(a_np, dtype=wp.vec3, device=device)
    points_b = wp.array(b_np, dtype=wp.vec3, device=device)
    capacity = int(2 * NEIGHBOURS * n) + 1024
    all_a = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=device)
    dims, shift = grid_shape(np.full(3, side), RADIUS, RADIUS)
    data = VoxelData(dims, shift, RADIUS, n, device=device)
    det = VoxelDetector(data, all_a, all_a, RADIUS, capacity=capacity)
    return _compare(f"uniform {n}", _Timed(det, points_a, points_b), points_a, points_b, RADIUS, capacity, repeats,
                    device, (32, 64, 128, 256), n <= brute_limit)


def bench_scene(name: str, repeats: int, device, gap_fraction: float = 0.4) -> dict:
    """The surfaces of a bundled scene's first collision pair, the way its Collision
    detects them (its own grid, "half" option and surface vertex lists), with body A
    moved rigidly along -z until its lowest surface vertex is ``gap_fraction`` of
    the radius above B's highest: a full contact patch under A. wp.HashGrid and
    brute force get the two surfaces as compact arrays, gathered outside the timing
    (a cost the detector pays inside it)."""
    from ..scene import load_scene

    device = wp.get_device(device)
    world = load_scene(name).build(device=str(device))
    world.simulator.close()  # only the collision is timed
    col = next(iter(world.collisions.values()))
    a, b = col.body_a, col.body_b
    sa, sb = a.surface_vertices_np, b.surface_vertices_np
    xa, xb = a.positions_np(), b.positions_np()
    xa[:, 2] -= xa[sa, 2].min() - (xb[sb, 2].max() + gap_fraction * col.radius)
    a.positions.assign(xa)
    points_a = wp.array(xa[sa], dtype=wp.vec3, device=device)
    points_b = wp.array(xb[sb], dtype=wp.vec3, device=device)
    capacity = col.detector.capacity
    to_a = np.full(a.num_vertices, -1, np.int64)
    to_a[sa] = np.arange(len(sa))
    to_b = np.full(b.num_vertices, -1, np.int64)
    to_b[sb] = np.arange(len(sb))
    timed = _Timed(col.detector, a.positions, b.positions, to_a, to_b)
    return _compare(f"{name} surfaces", timed, points_a, points_b, col.radius, capacity, repeats, device,
                    (16, 32, 64, 128), True)


def run(sizes=(10_000, 100_000, 1_000_000), repeats: int = 5, device="cpu", scenes=("cylinder_press",),
        out=print, finders: int | None = 100_000) -> list[dict]:
    """Times every method on uniform points of each size and on each scene's surfaces,
    prints a table through ``out``, returns the rows; then, at ``finders`` points per
    side (None: skipped), ``find_contacts`` against a wp.HashGrid two-pass extraction
    and the vertex-triangle finder against brute force and wp.Mesh (``find_bench``)."""
    if repeats < 5:
        raise ValueError(f"repeats must be at least 5 (the median of 5 runs), got {repeats!r}")
    wp.init()
    rows = [bench_size(int(n), repeats, device) for n in sizes]
    rows += [bench_scene(name, repeats, device) for name in scenes]
    out(f"device {wp.get_device(device)}, one thread each, median of {repeats} warm runs (build + query + pairs) [ms]; "
        f"uniform: radius {RADIUS} m, ~{NEIGHBOURS:g} neighbours")
    out(f"{'case':>24} {'A':>8} {'B':>8} {'pairs':>9} {'voxel':>9} {'hashgrid':>9} {'(dim)':>5} {'brute':>9} "
        f"{'hash/vox':>8} {'brute/vox':>9} {'same':>5}")
    for r in rows:
        brute = f"{r['brute']:9.2f}" if "brute" in r else f"{'-':>9}"
        ratio_b = f"{r['brute'] / r['voxel']:9.1f}" if "brute" in r else f"{'-':>9}"
        out(f"{r['case']:>24} {r['n_a']:>8} {r['n_b']:>8} {r['pairs']:>9} {r['voxel']:9.2f} {r['hashgrid']:9.2f} "
            f"{r['hash_dim']:>5} {brute} {r['hashgrid'] / r['voxel']:8.2f} {ratio_b} {str(r['identical']):>5}")
    if finders:
        from . import find_bench

        find_bench.run(int(finders), repeats, device, out=out)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--scenes", nargs="*", default=["cylinder_press"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    run(tuple(args.sizes), args.repeats, args.device, scenes=tuple(args.scenes))


if __name__ == "__main__":
    main()
