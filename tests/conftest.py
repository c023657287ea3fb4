"""Shared fixtures: every test that takes ``device`` runs on the CPU and, where a GPU
is present, on CUDA too. Also how the suite shares out over pytest-xdist workers
(``pytest -n auto``, what .ci/run does): see ``pytest_collection_modifyitems``."""

import os

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no greeting or module-load lines

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def hex_grid(cells=(2, 2, 2), spacing=0.01, origin=(0.0, 0.0, 0.0)):
    """A regular block of hexahedral cells: vertices (N, 3) [m], cells (C, 8) in bit order."""
    nx, ny, nz = cells
    ijk = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij"), -1)
    vertices = ijk.reshape(-1, 3) * spacing + np.asarray(origin, dtype=float)
    vid = np.arange(len(vertices)).reshape(nx + 1, ny + 1, nz + 1)
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    corners = [vid[c[:, 0] + (b & 1), c[:, 1] + (b >> 1 & 1), c[:, 2] + (b >> 2 & 1)] for b in range(8)]
    return vertices, np.stack(corners, axis=1)


def point_triangle_distances(x, tri_points):
    """Unsigned distances (T,) [m] from x (3,) to triangles (T, 3, 3), float64: the
    plane distance where the projection is inside, else the nearest edge."""
    a, b, c = tri_points[:, 0], tri_points[:, 1], tri_points[:, 2]
    n = np.cross(b - a, c - a)
    area2 = np.einsum("ij,ij->i", n, n)
    ok = area2 > 0
    nn = np.where(ok[:, None], n / np.sqrt(np.where(ok, area2, 1.0))[:, None], 0.0)
    q = x - np.einsum("ij,ij->i", x - a, nn)[:, None] * nn
    inside = ok.copy()
    for p0, p1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(p1 - p0, q - p0), n) >= 0
    plane = np.linalg.norm(x - q, axis=1)

    def seg(p0, p1):
        e = p1 - p0
        t = np.clip(np.einsum("ij,ij->i", x - p0, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0, 1)
        return np.linalg.norm(x - (p0 + t[:, None] * e), axis=1)

    edges = np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(c, a))
    return np.where(inside, plane, edges)


@pytest.fixture
def block():
    """Factory: a hex-grid Body, ``block(cells, spacing, material, device=..., **kw)``."""
    from voxcol import Body, Material

    def make(cells=(2, 2, 2), spacing=0.01, material=None, origin=(0.0, 0.0, 0.0), **kw):
        v, c = hex_grid(cells, spacing, origin)
        return Body.from_hex_mesh(v, c, material or Material(), spacing=spacing, **kw)

    return make


@pytest.fixture
def hex_mesh():
    """``hex_grid`` itself, for tests that shape the vertices before building a Body."""
    return hex_grid


@pytest.fixture
def triangle_distances():
    """``point_triangle_distances`` itself: a numpy brute-force reference."""
    return point_triangle_distances


@pytest.fixture
def corner_down() -> np.ndarray:
    """A rotation (3 x 3) that turns the unit cube's diagonal (1, 1, 1) to -z: corner 0
    lowest, for tests that stand a cube on its corner."""
    a = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)
    b = np.array([0.0, 0.0, -1.0])
    v, c = np.cross(a, b), float(a @ b)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


# The longest tests (seconds: `pytest --durations=60`, serial, 2195 s in all, at load
# average 4-5 on the 2 cores). Under xdist they are queued ahead of the rest, so that
# no worker starts one of them while the other has only a few seconds left: the suite
# then ends about when its halves do. xdist hands each worker two units at the start
# (1 and 3 to the first, 2 and 4 to the second), hence the 106 s sweep before the 206 s
# punch: 592 s and 422 s, and the next units go to whichever worker is free.
LONGEST_FIRST = (
    "tests/test_validation.py::test_flat_punch_on_the_finer_lattices_reproduces_the_readme_table[cpu-0.0033]",  # 486
    "tests/test_run.py::test_implant_fills_on_schedule[explicit]",  # 216
    "tests/test_sweep.py::test_sweep_on_two_workers_matches_separate_runs_and_resumes",  # 106
    "tests/test_mesh_lattice.py::test_the_bunny_builds_at_two_spacings",  # 116-182 (measured on its own branch)
    "tests/test_validation.py::test_flat_punch_at_three_depths_reproduces_the_readme_table[cpu]",  # 206
    "tests/test_sweep.py::test_bench_sweep_times_both_sides_and_prints_the_ratio",  # 77
    "tests/test_cells.py::test_deep_press_folds_cells_with_springs_alone_and_none_with_the_volume_term[cpu]",  # 77
    "tests/test_sweep.py::test_an_interrupted_sweep_resumes_without_redoing_finished_cases",  # 77
    "tests/test_run.py::test_implant_fills_on_schedule[implicit]",  # 70
)


def pytest_collection_modifyitems(config, items):
    """Under xdist: tests that share one module-scoped fixture value (one end-to-end run
    read by several tests) go to one worker (an ``xdist_group`` per fixture and
    parameter), so that the run is made once, not once in each worker; and the
    ``LONGEST_FIRST`` tests are moved to the front of the queue. A plain serial run is
    left in pytest's order."""
    if "PYTEST_XDIST_WORKER" not in os.environ:  # set in each xdist worker, where collection runs
        return
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        for name in info.names_closure if info else ():
            defs = info.name2fixturedefs.get(name)
            if defs and defs[-1].scope == "module":
                param = getattr(item, "callspec", None) and item.callspec.params.get(name)
                # no "]" in the name: xdist takes "...]@group" for a parameter holding "@"
                item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}.{name}:{param}"))
    rank = {nodeid: i for i, nodeid in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid, len(rank)))  # stable: the rest keep their order
