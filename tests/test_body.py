"""Body construction: the per-cell rule, the surface, and rejection of bad input."""

import numpy as np
import pytest

from voxcol import Body, Material
from voxcol.body import hex_volumes, signed_volume

# Per-cell coefficients (k = c*E*h), typed in from the README's derivation, not read
# from voxcol.materials; tests/test_materials.py derives their isotropy with numpy.
K_EDGE, K_FACE, K_BODY = 11 / 70, 3 / 35, 6 / 35


@pytest.mark.parametrize("neighbourhood, coefficients", [(26, (K_EDGE, K_FACE, K_BODY)), (18, (0.1, 0.2, 0.0))])
def test_single_cell_springs_follow_the_rule(block, device, neighbourhood, coefficients):
    # 18-neighbourhood: isotropy asks k_edge = k_face = 0.4*E*h in bulk, so 1/10 and 1/5 per cell.
    # Damping: the README's "by the same rule as E", with the viscosity eta [Pa*s] for E.
    e, eta, h = 3000.0, 7.0, 0.01
    body = block((1, 1, 1), h, Material(youngs_modulus=e, viscosity=eta), device=device, neighbourhood=neighbourhood)
    assert body.num_vertices == 8 and body.num_springs == {26: 28, 18: 24}[neighbourhood]
    k = body.springs.stiffness.numpy()
    c = body.springs.damping.numpy()
    lengths = body.springs.rest_length.numpy()
    for cls, coefficient in enumerate(coefficients, start=1):
        sel = np.isclose(lengths, h * np.sqrt(cls))
        assert sel.sum() == ((12, 12, 4)[cls - 1] if coefficient else 0)
        np.testing.assert_allclose(k[sel], coefficient * e * h, rtol=1e-6)  # float32 stiffness
        np.testing.assert_allclose(c[sel], coefficient * eta * h, rtol=1e-6)


def test_interior_links_sum_the_cells_that_share_them(block, device):
    h = 0.01
    body = block((2, 2, 2), h, Material(youngs_modulus=1000.0), device=device)
    x = body.rest_positions.numpy()
    centre = int(np.flatnonzero(np.all(np.isclose(x, h), axis=1))[0])
    pairs = body.spring_pairs_np
    k = body.springs.stiffness.numpy()
    axis = [s for s, (i, j) in enumerate(pairs) if centre in (i, j) and np.isclose(np.linalg.norm(x[i] - x[j]), h)]
    assert len(axis) == 6
    np.testing.assert_allclose(k[axis], 4 * K_EDGE * 1000.0 * h, rtol=1e-6)


def test_surface_is_closed_outward_and_encloses_the_block(block, device):
    body = block((3, 2, 4), 0.01, device=device)
    tris = body.surface_triangles_np
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # each directed edge once
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert np.all(counts == 2)
    assert signed_volume(body.rest_positions.numpy(), tris) == pytest.approx(24e-6, rel=1e-5)
    interior = (3 - 1) * (2 - 1) * (4 - 1)
    assert len(body.surface_vertices_np) == body.num_vertices - interior


def test_spatial_order_keeps_neighbours_close(block, device):
    body = block((16, 16, 4), 0.01, device=device)
    gaps = np.abs(np.diff(body.spring_pairs_np, axis=1)).ravel()
    unordered = block((16, 16, 4), 0.01, device=device, spatial_order=False)
    assert np.median(gaps) < np.median(np.abs(np.diff(unordered.spring_pairs_np, axis=1)))


def test_inverted_cell_and_bad_arrays_are_refused(device):
    v = np.array([[c & 1, c >> 1 & 1, c >> 2 & 1] for c in range(8)], float) * 0.01
    cells = np.arange(8)[None]
    assert hex_volumes(v, cells)[0] == pytest.approx(1e-6)
    with pytest.raises(ValueError, match="inverted"):
        Body.from_hex_mesh(v, cells[:, [1, 0, 3, 2, 5, 4, 7, 6]], Material(), device=device)
    with pytest.raises(ValueError, match="vertices must have shape"):
        Body.from_hex_mesh(v[:, :2], cells, Material(), device=device)
    with pytest.raises(ValueError, match="vertices must be finite"):
        Body.from_hex_mesh(np.where(v == 0, np.nan, v), cells, Material(), device=device)
    with pytest.raises(ValueError, match="cells must hold integers"):
        Body.from_hex_mesh(v, cells.astype(float), Material(), device=device)
    with pytest.raises(ValueError, match="cells must index"):
        Body.from_hex_mesh(v, cells + 1, Material(), device=device)
    with pytest.raises(ValueError, match="neighbourhood"):
        Body.from_hex_mesh(v, cells, Material(), neighbourhood=6, device=device)
    with pytest.raises(ValueError, match="materials"):
        Body.from_hex_mesh(v, cells, "fat", device=device)


@pytest.mark.parametrize("field,value,match", [
    ("masses", [1.0, 0.0], "masses must be positive"),
    ("rest_lengths", [-1.0], "rest_lengths must be positive"),
    ("stiffness", [float("nan")], "stiffness must be finite"),
    ("damping", [-0.1], "damping must be non-negative"),
    ("spring_pairs", [[0, 2]], "spring_pairs must index"),
])
def test_body_names_the_bad_parameter(field, value, match, device):
    args = dict(positions=[[0, 0, 0], [0, 0, 1.0]], masses=[1.0, 1.0], spring_pairs=[[0, 1]], rest_lengths=[1.0],
                stiffness=[1.0], damping=[0.0], surface_triangles=np.zeros((0, 3), int))
    args[field] = value
    with pytest.raises(ValueError, match=match):
        Body(**args, device=device)
