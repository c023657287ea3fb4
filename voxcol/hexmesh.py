"""Bit-ordered hexahedral meshes: the springs, masses and surface of ``Body.from_hex_mesh``.

A cell lists its 8 corners by bits: corner c sits at (c & 1, c >> 1 & 1, c >> 2 & 1)
of the unit cube. Everything here is numpy on the host and works in whatever vertex
numbering it is given; ``Body.from_hex_mesh`` checks the input and chains the steps.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple, Sequence

import numpy as np

from .kernels.cells import KUHN_TETS
from .materials import CELL_COEFFICIENTS, Material

# Links of class n join corners differing in n bits (edges, face and body diagonals).
HEX_LINKS = {
    n: np.array([(a, b) for a, b in itertools.combinations(range(8), 2) if bin(a ^ b).count("1") == n], dtype=np.int64)
    for n in (1, 2, 3)
}


def _hex_faces() -> np.ndarray:
    """The 6 faces of a bit-ordered hexahedron as corner quads, outward counter-clockwise."""
    faces = []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            quad = []
            for ub, uc in ((0, 0), (1, 0), (1, 1), (0, 1)):
                quad.append((side << axis) | (ub << b) | (uc << c))
            faces.append(quad if side == 1 else quad[::-1])
    return np.array(faces, dtype=np.int64)


HEX_FACES = _hex_faces()


def hex_volumes(vertices: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Volume [m^3] of each hexahedral cell, from its 12 boundary triangles."""
    corners = vertices[cells]  # (C, 8, 3)
    quads = corners[:, HEX_FACES]  # (C, 6, 4, 3)
    vol = np.zeros(len(cells))
    for tri in ((0, 1, 2), (0, 2, 3)):
        a, b, c = (quads[:, :, t] for t in tri)
        vol += np.einsum("cfi,cfi->c", a, np.cross(b, c)) / 6.0
    return vol


def kuhn_volumes(vertices: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Volume [m^3] of each hexahedral cell as the cell volume term's kernel sums it: its
    6 Kuhn tetrahedra along the diagonal 0-7 (``kernels.cells``). It is ``hex_volumes``
    where the faces are planar; on a warped cell (a mesh body's relaxed surface cells)
    the two differ, and a rest volume that is not this one pushes at rest."""
    vol = np.zeros(len(cells))
    for tet in _kuhn_tetrahedra(vertices[cells]):
        vol += tet
    return vol


def _kuhn_tetrahedra(p: np.ndarray):
    """The signed volumes [m^3] of the 6 Kuhn tetrahedra of cells with corners ``p``
    (C, 8, 3), one (C,) array per tetrahedron in ``KUHN_TETS`` order."""
    for a, b, c, d in KUHN_TETS:
        yield np.einsum("ij,ij->i", p[:, b] - p[:, a], np.cross(p[:, c] - p[:, a], p[:, d] - p[:, a])) / 6.0


_CORNER_SIGNS = np.array([[1 - 2 * ((c >> a) & 1) for a in range(3)] for c in range(8)], dtype=np.float64)


def cell_quality(x: np.ndarray, cells: np.ndarray, h: float) -> np.ndarray:
    """Per cell: the smaller of its smallest corner Jacobian over h^3 and its smallest
    Kuhn tetrahedron over a regular one's (h^3/6): 1 for a cube, <= 0 when inverted."""
    p = x[cells]  # (C, 8, 3)
    q = np.full(len(cells), np.inf)
    for c in range(8):  # the corner's three edges' triple product (np.linalg.det took half a bunny's build)
        e = [(p[:, c ^ (1 << a)] - p[:, c]) * _CORNER_SIGNS[c, a] for a in range(3)]
        q = np.minimum(q, np.einsum("ij,ij->i", e[0], np.cross(e[1], e[2])) / h ** 3)
    for vol in _kuhn_tetrahedra(p):
        q = np.minimum(q, vol / (h ** 3 / 6.0))
    return q


def _morton_keys(points: np.ndarray, cell: float) -> np.ndarray:
    """Z-order keys of points quantised to ``cell`` [m], 21 bits an axis."""
    q = np.floor((points - points.min(axis=0)) / cell).astype(np.uint64)
    q = np.minimum(q, (1 << 21) - 1)
    key = np.zeros(len(points), dtype=np.uint64)
    for bit in range(21):
        for axis in range(3):
            key |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return key


def vertex_order(vertices: np.ndarray, cells: np.ndarray, cell_size: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the cells use, renumbered: (order, new_index).

    Vertices that no cell uses carry no mass and are dropped. With ``cell_size`` [m]
    the kept vertices follow a Z-order curve at that quantisation, so that neighbours
    in space are near in memory; with None they keep their given order.
    order: (M,) given index of each new vertex; new_index: (N,) new index of each
    given vertex, -1 for a dropped one.
    """
    used = np.unique(cells)
    order = used
    if cell_size is not None:
        order = used[np.argsort(_morton_keys(vertices[used], cell_size), kind="stable")]
    new_index = np.full(len(vertices), -1, dtype=np.int64)
    new_index[order] = np.arange(len(order))
    return order, new_index


class HexSprings(NamedTuple):
    """The springs of a hex mesh, one per distinct corner pair (``cell_springs``)."""

    pairs: np.ndarray  # (S, 2) int64, lower vertex index first, sorted
    rest: np.ndarray  # (S,) rest lengths [m]
    stiffness: np.ndarray  # (S,) [N/m]
    damping: np.ndarray  # (S,) [N*s/m]
    laws: np.ndarray  # (S,) law ids
    law_params: np.ndarray  # (S, 2)
    material: np.ndarray  # (S,) index into the materials of the law each spring takes


def cell_springs(vertices: np.ndarray, cells: np.ndarray, materials: Sequence[Material], cell_materials: np.ndarray,
                 neighbourhood: int, name: str) -> HexSprings:
    """Springs by the rule of ``voxcol.materials``: every cell adds a spring along each
    link of the classes of ``neighbourhood``, k = coefficient * E * h and c =
    coefficient * viscosity * h with h = link length / sqrt(link class); a link that
    several cells share sums their contributions.

    vertices (N, 3) [m]; cells (C, 8) bit-ordered; cell_materials (C,) indices into
    ``materials``. ValueError naming ``name`` if two corners coincide.
    """
    x, cm, mats = vertices, cell_materials, materials
    youngs = np.array([m.spring_youngs_modulus for m in mats])[cm]
    viscosity = np.array([m.viscosity for m in mats])[cm]

    pair_list, k_list, c_list, mat_list = [], [], [], []
    for link_class, coefficient in CELL_COEFFICIENTS[neighbourhood].items():
        local = HEX_LINKS[link_class]
        p = cells[:, local].reshape(-1, 2)
        length = np.linalg.norm(x[p[:, 1]] - x[p[:, 0]], axis=1)
        h_eq = length / np.sqrt(link_class)
        pair_list.append(np.sort(p, axis=1))
        k_list.append(coefficient * np.repeat(youngs, len(local)) * h_eq)
        c_list.append(coefficient * np.repeat(viscosity, len(local)) * h_eq)
        mat_list.append(np.repeat(cm, len(local)))
    all_pairs = np.concatenate(pair_list)
    all_k = np.concatenate(k_list)
    all_c = np.concatenate(c_list)
    all_mat = np.concatenate(mat_list)
    # One int64 key per pair: np.unique on rows is ~10x slower (warm start).
    n_vertices = len(x)
    keys, inverse = np.unique(all_pairs[:, 0] * n_vertices + all_pairs[:, 1], return_inverse=True)
    pairs = np.stack([keys // n_vertices, keys % n_vertices], axis=1)
    inverse = inverse.ravel()
    k = np.bincount(inverse, weights=all_k, minlength=len(pairs))
    c = np.bincount(inverse, weights=all_c, minlength=len(pairs))
    # A link between materials takes the law of the cell that gives it most stiffness.
    best = np.lexsort((-all_k, inverse))
    first = np.ones(len(best), dtype=bool)
    first[1:] = inverse[best][1:] != inverse[best][:-1]
    link_material = np.empty(len(pairs), dtype=np.int64)
    link_material[inverse[best][first]] = all_mat[best][first]
    rest = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    if np.any(rest <= 0.0):
        raise ValueError(f"{name}: two cell corners coincide (a zero-length link)")
    laws = np.array([m.law_id for m in mats])[link_material]
    law_params = np.array([m.law_params for m in mats], dtype=np.float64).reshape(-1, 2)[link_material]
    return HexSprings(pairs, rest, k, c, laws, law_params, link_material)


def lumped_masses(num_vertices: int, cells: np.ndarray, cell_masses: np.ndarray) -> np.ndarray:
    """Vertex masses [kg], (num_vertices,): each cell's mass [kg] split equally over its 8 corners."""
    masses = np.zeros(num_vertices)
    np.add.at(masses, cells.ravel(), np.repeat(cell_masses / 8.0, 8))
    return masses


def boundary_triangles(cells: np.ndarray) -> np.ndarray:
    """The mesh's surface, (T, 3): the cell faces that belong to exactly one cell, each
    split into two triangles, outward counter-clockwise."""
    faces = cells[:, HEX_FACES].reshape(-1, 4)
    # A face shared by two cells appears twice (as the same sorted corner set):
    # sort the keys (lexsort, much faster than np.unique on rows) and keep singles.
    key = np.sort(faces, axis=1)
    face_order = np.lexsort(key.T[::-1])
    sk = key[face_order]
    differs = np.any(sk[1:] != sk[:-1], axis=1)
    single = np.ones(len(sk), dtype=bool)
    single[1:] &= differs
    single[:-1] &= differs
    boundary = faces[np.sort(face_order[single])]
    return np.concatenate([boundary[:, [0, 1, 2]], boundary[:, [0, 2, 3]]])
