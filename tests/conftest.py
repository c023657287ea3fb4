"""Shared fixtures: every test that takes ``device`` runs on the CPU and, where a GPU
is present, on CUDA too."""

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no greeting or module-load lines

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def hex_grid(cells=(2, 2, 2), spacing=0.01, origin=(0.0, 0.0, 0.0)):
    """A regular block of hexahedral cells: vertices (N, 3) [m], cells (C, 8) in bit order."""
    import numpy as np

    nx, ny, nz = cells
    ijk = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij"), -1)
    vertices = ijk.reshape(-1, 3) * spacing + np.asarray(origin, dtype=float)
    vid = np.arange(len(vertices)).reshape(nx + 1, ny + 1, nz + 1)
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    corners = [vid[c[:, 0] + (b & 1), c[:, 1] + (b >> 1 & 1), c[:, 2] + (b >> 2 & 1)] for b in range(8)]
    return vertices, np.stack(corners, axis=1)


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
