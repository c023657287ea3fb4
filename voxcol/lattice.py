"""Builders of hexahedral tissue lattices: slab, cylinder, ellipsoid (solid or shell).

Each builder makes a structured hex mesh in numpy (vertices [m], cells in the bit
corner order of ``Body.from_hex_mesh``) and hands it to ``Body.from_hex_mesh`` with
named vertex sets, so this module compiles no Warp kernels and only touches the
device through the Body it returns.

Spacing. Every builder takes a target ``spacing`` [m]. Along each dimension it uses
the whole number of cells whose spacing is closest to the target in ratio, so the
actual spacing is within sqrt(2) of the target (never more than 1.5x away); a
spacing larger than the body is refused rather than silently stretched.

Curved bodies are not voxelised. The cylinder maps a square grid onto the disk and
the ellipsoid maps a cube grid onto the ball (``voxcol.shape_maps``), so their
boundary vertices lie exactly on the analytic surface and the meshed volume
converges as O(h^2) instead of the O(h) of a staircase. The default "concentric"
maps keep every cell a sizeable fraction of a regular one; the smooth "elliptical"
maps collapse the cells at the square's corners (cube's edges), which makes those
vertices light and stiff and cuts the stable explicit time step (about 10x for a
ball 16 cells across).

Every returned Body also carries, in its own vertex numbering:

    cells_np: (C, 8) int32 hex cells, bit corner order
    cell_materials_np: (C,) int32 index into ``body.materials`` of each cell
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import _checks
from .body import Body, signed_volume
from .materials import CELL_COEFFICIENTS, DEFAULT_NEIGHBOURHOOD, Material
from .shape_maps import MAPPINGS, _check_mapping, cube_to_ball, square_to_disk

__all__ = ["slab", "cylinder", "ellipsoid", "cavity_triangles", "cavity_volume", "square_to_disk", "cube_to_ball"]


# -- argument checks ---------------------------------------------------------------
def _check_common(name, neighbourhood, device) -> str:
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    if isinstance(neighbourhood, bool) or neighbourhood not in CELL_COEFFICIENTS:
        raise ValueError(f"{name}: neighbourhood must be 18 or 26, got {neighbourhood!r}")
    if device is not None and not isinstance(device, str) and not hasattr(device, "alias"):
        raise ValueError(f"{name}: device must be None, a device name such as 'cpu' or 'cuda:0', "
                         f"or a warp Device, got {device!r}")
    return name


def _check_material(label: str, value) -> Material:
    if not isinstance(value, Material):
        raise ValueError(f"{label} must be a voxcol Material, got {value!r}")
    return value


def _check_spacing(name: str, spacing, extents: dict[str, float]) -> float:
    h = _checks.positive(f"{name}: spacing", spacing)
    # A single cell wider than the body would put the actual spacing arbitrarily far
    # from the target; refuse instead of building something the caller did not ask for.
    for label, length in extents.items():
        if h > length * (1.0 + 1e-12):
            raise ValueError(f"{name}: spacing must not exceed the body's {label} ({length!r} m), got {spacing!r}")
    return h


def cells_along(length: float, spacing: float) -> int:
    """Whole number of cells (>= 1) over ``length`` whose size is closest in ratio to ``spacing``."""
    x = length / spacing
    lo = max(1, math.floor(x))
    hi = lo + 1
    return lo if abs(math.log(x / lo)) <= abs(math.log(hi / x)) else hi


# -- shared helpers ----------------------------------------------------------------
def _grid_cells(shape: tuple[int, int, int]) -> np.ndarray:
    """Bit-ordered cells of a structured (ni+1, nj+1, nk+1) vertex grid, id = (k*(nj+1)+j)*(ni+1)+i."""
    ni, nj, nk = shape
    vi, vj = ni + 1, nj + 1
    k, j, i = np.meshgrid(np.arange(nk), np.arange(nj), np.arange(ni), indexing="ij")
    base = ((k * vj + j) * vi + i).reshape(-1)
    corner = np.array([(c & 1) + ((c >> 1) & 1) * vi + ((c >> 2) & 1) * vi * vj for c in range(8)])
    return base[:, None] + corner[None, :]


def _grid_ids(shape: tuple[int, int, int]) -> np.ndarray:
    """(nk+1, nj+1, ni+1) array of the vertex ids that ``_grid_cells`` uses."""
    ni, nj, nk = shape
    return np.arange((ni + 1) * (nj + 1) * (nk + 1)).reshape(nk + 1, nj + 1, ni + 1)


def _build(vertices, cells, materials, cell_materials, *, vertex_sets, spacing, name, device,
           neighbourhood, fixed=None) -> Body:
    body = Body.from_hex_mesh(
        vertices, cells, materials, cell_materials,
        neighbourhood=neighbourhood, fixed=fixed, spacing=spacing, name=name, device=device,
        vertex_sets=vertex_sets,
    )
    new_index = np.empty(len(vertices), dtype=np.int64)
    new_index[body.original_index] = np.arange(len(body.original_index))
    body.cells_np = new_index[cells].astype(np.int32)
    body.cell_materials_np = np.zeros(len(cells), dtype=np.int32) if cell_materials is None \
        else np.asarray(cell_materials, dtype=np.int32)
    return body


# -- slab ----------------------------------------------------------------------------
def slab(
    size,
    spacing: float,
    layers: Material | Sequence[tuple[float, Material]],
    *,
    center=(0.0, 0.0, 0.0),
    fix_bottom: bool = True,
    pocket=None,
    name: str = "slab",
    device=None,
    neighbourhood: int = DEFAULT_NEIGHBOURHOOD,
) -> Body:
    """A rectangular tissue block, optionally layered (skin over fat), optionally with a pocket.

    size: (lx, ly, lz) [m]; the block spans x in [cx - lx/2, cx + lx/2], y likewise and
        z in [cz - lz, cz], so its top surface lies at z = cz
    spacing: target lattice spacing [m]
    layers: one Material, or a list of (thickness [m], Material) from the TOP down.
        The thicknesses must sum to lz within half a cell (they are then scaled to
        sum to lz exactly); each layer gets a whole number of cells, at least 1, and
        its cells are its thickness over that number tall, so every interface lies
        exactly where asked (a layer thinner than ``spacing`` gets flat cells)
    center: (cx, cy, cz) [m], the centre of the top face
    fix_bottom: pin the bottom face
    pocket: None, or (center (3,) [m], semi_axes (3,) [m]) of an ellipsoid whose cells
        (any corner inside) are cut out, together with everything below its centre
        inside its outline: the cavity an implant or expander lies in, open down to
        the slab's bottom (the chest wall) so no tissue is trapped under the implant
    name, device, neighbourhood: as ``Body.from_hex_mesh``

    vertex_sets: "top" (z = cz), "bottom" (z = cz - lz), "sides" (the four lateral
    faces, their edges included), "pocket" (the pocket's wall, when there is one). ``body.cell_materials_np`` indexes ``body.materials``,
    which lists the layers top down.
    """
    name = _check_common(name, neighbourhood, device)
    dims = _checks.vector3(f"{name}: size", size)
    for label, v in zip(("lx", "ly", "lz"), dims):
        _checks.positive(f"{name}: size {label}", v)
    lx, ly, lz = (float(v) for v in dims)
    c = _checks.vector3(f"{name}: center", center)
    if not isinstance(fix_bottom, (bool, np.bool_)):
        raise ValueError(f"{name}: fix_bottom must be True or False, got {fix_bottom!r}")
    h = _check_spacing(name, spacing, {"size lx": lx, "size ly": ly, "size lz": lz})

    if isinstance(layers, Material):
        thickness, mats = [lz], [layers]
        counts = [cells_along(lz, h)]
    else:
        if isinstance(layers, (str, bytes)) or not hasattr(layers, "__len__") or len(layers) == 0:
            raise ValueError(f"{name}: layers must be a Material or a non-empty list of "
                             f"(thickness [m], Material), got {layers!r}")
        thickness, mats = [], []
        for i, layer in enumerate(layers):
            if not isinstance(layer, (tuple, list)) or len(layer) != 2:
                raise ValueError(f"{name}: layers[{i}] must be a (thickness [m], Material) pair, got {layer!r}")
            thickness.append(_checks.positive(f"{name}: layers[{i}] thickness", layer[0]))
            mats.append(_check_material(f"{name}: layers[{i}] material", layer[1]))
        total = sum(thickness)
        if abs(total - lz) > 0.5 * h:
            raise ValueError(f"{name}: layers thicknesses must sum to size lz = {lz!r} m within half a cell "
                             f"({0.5 * h:.3g} m), got {total!r} m")
        thickness = [t * lz / total for t in thickness]
        counts = [cells_along(t, h) for t in thickness]

    nx, ny = cells_along(lx, h), cells_along(ly, h)
    nz = sum(counts)
    x = c[0] - 0.5 * lx + lx * np.arange(nx + 1) / nx
    y = c[1] - 0.5 * ly + ly * np.arange(ny + 1) / ny
    # Depths are accumulated from the top so the top face sits at z = cz exactly.
    depth = [0.0]
    cell_layer = []
    for li, (t, n) in enumerate(zip(thickness, counts)):
        start = depth[-1]
        depth.extend(start + t * (np.arange(1, n + 1) / n))
        cell_layer.extend([li] * n)
    depth = np.array(depth)
    depth[-1] = lz
    z = c[2] - depth[::-1]
    layer_of_zcell = np.array(cell_layer[::-1], dtype=np.int64)  # bottom-up

    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    vertices = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    cells = _grid_cells((nx, ny, nz))
    cell_materials = np.repeat(layer_of_zcell, nx * ny)

    ids = _grid_ids((nx, ny, nz))
    sides = np.unique(np.concatenate([ids[:, :, 0].ravel(), ids[:, :, -1].ravel(),
                                      ids[:, 0, :].ravel(), ids[:, -1, :].ravel()]))
    vertex_sets = {"top": ids[-1].ravel(), "bottom": ids[0].ravel(), "sides": sides}
    if pocket is not None:
        if not isinstance(pocket, (tuple, list)) or len(pocket) != 2:
            raise ValueError(f"{name}: pocket must be (center, semi_axes), got {pocket!r}")
        p_center = _checks.vector3(f"{name}: pocket center", pocket[0])
        p_axes = _checks.vector3(f"{name}: pocket semi_axes", pocket[1])
        for label, v in zip("abc", p_axes):
            _checks.positive(f"{name}: pocket semi-axis {label}", v)
        # A cell goes when any corner is in the pocket, so every vertex left keeps
        # the pocket's clearance from the implant (a centroid test would leave
        # corners up to half a cell diagonal inside it).
        r = (vertices[cells] - p_center) / p_axes  # (C, 8, 3)
        in_corner = ((r ** 2).sum(axis=2) < 1.0) | ((r[..., 2] < 0.0) & ((r[..., :2] ** 2).sum(axis=2) < 1.0))
        inside = in_corner.any(axis=1)
        if inside.all():
            raise ValueError(f"{name}: the pocket {pocket!r} removes the whole slab")
        vertex_sets["pocket"] = np.intersect1d(np.unique(cells[inside]), np.unique(cells[~inside]))
        cells, cell_materials = cells[~inside], cell_materials[~inside]
    actual = min(lx / nx, ly / ny, min(t / n for t, n in zip(thickness, counts)))
    return _build(vertices, cells, mats, cell_materials, vertex_sets=vertex_sets, spacing=actual,
                  name=name, device=device, neighbourhood=neighbourhood,
                  fixed=vertex_sets["bottom"] if fix_bottom else None)


# -- cylinder ------------------------------------------------------------------------
def cylinder(
    radius: float,
    height: float,
    spacing: float,
    material: Material,
    *,
    center=(0.0, 0.0, 0.0),
    mapping: str = "concentric",
    edge_radius: float = 0.0,
    name: str = "cylinder",
    device=None,
    neighbourhood: int = DEFAULT_NEIGHBOURHOOD,
) -> Body:
    """A solid cylinder along z: a square grid mapped onto the disk, extruded.

    radius [m], height [m]: the cylinder spans z in [cz - height/2, cz + height/2]
    spacing: target lattice spacing [m], along the radius and along z
    material: its Material
    center: (cx, cy, cz) [m], the centre of the cylinder
    mapping: "concentric" (default) or "elliptical", see ``square_to_disk``
    edge_radius: [m] the rims of both end faces rounded to a quarter circle of this
        radius (0: sharp rims; at most the radius and half the height), see
        ``round_rims``: a real indenter's edge, which spreads the load a sharp rim
        puts on the few vertices at its corner

    The cross-section is a 2n x 2n grid (n = radius / spacing, rounded) on [-1, 1]^2
    sent onto the disk, so the lateral surface is a faceted cylinder with 8n vertices
    on the circle and the volume converges as O(h^2). Whatever the map, the vertex at
    each of the square's corners belongs to one cell only, whose outer angle there
    tends to 180 degrees; the concentric map keeps that cell's area equal to the
    others', the elliptical map lets it shrink like 1/n (tiny corner masses, hence a
    smaller stable explicit time step).

    vertex_sets: "top", "bottom", "side" (the curved surface, rims included).
    """
    name = _check_common(name, neighbourhood, device)
    r = _checks.positive(f"{name}: radius", radius)
    length = _checks.positive(f"{name}: height", height)
    _check_material(f"{name}: material", material)
    c = _checks.vector3(f"{name}: center", center)
    _check_mapping(name, mapping)
    h = _check_spacing(name, spacing, {"radius": r, "height": length})
    e = _checks.non_negative(f"{name}: edge_radius", edge_radius)
    if e > min(r, 0.5 * length) * (1.0 + 1e-12):
        raise ValueError(f"{name}: edge_radius must not exceed the radius ({r!r} m) or half the height "
                         f"({0.5 * length!r} m), got {edge_radius!r}")

    n = cells_along(r, h)
    nz = cells_along(length, h)
    u = np.arange(-n, n + 1) / n
    vv, uu = np.meshgrid(u, u, indexing="ij")
    dx, dy = square_to_disk(uu.ravel(), vv.ravel(), mapping)
    z = c[2] - 0.5 * length + length * np.arange(nz + 1) / nz
    m = len(dx)
    vertices = np.empty(((nz + 1) * m, 3))
    vertices[:, 0] = np.tile(c[0] + r * dx, nz + 1)
    vertices[:, 1] = np.tile(c[1] + r * dy, nz + 1)
    vertices[:, 2] = np.repeat(z, m)
    vertices[:, 2][: m] = c[2] - 0.5 * length  # ends exactly where asked
    vertices[:, 2][-m:] = c[2] + 0.5 * length
    if e > 0.0:
        vertices = round_rims(vertices, c, r, length, e)
    cells = _grid_cells((2 * n, 2 * n, nz))

    ids = _grid_ids((2 * n, 2 * n, nz))
    side = np.unique(np.concatenate([ids[:, :, 0].ravel(), ids[:, :, -1].ravel(),
                                     ids[:, 0, :].ravel(), ids[:, -1, :].ravel()]))
    vertex_sets = {"top": ids[-1].ravel(), "bottom": ids[0].ravel(), "side": side}
    return _build(vertices, cells, [material], None, vertex_sets=vertex_sets, spacing=min(r / n, length / nz),
                  name=name, device=device, neighbourhood=neighbourhood)


def round_rims(vertices: np.ndarray, center, radius: float, height: float, edge_radius: float) -> np.ndarray:
    """The vertices of a cylinder along z with both rims rounded: in each rim's corner
    square of side e = edge_radius [m] (within e of the side and of the end face, in
    the (distance from the axis, height) plane), a point at (s, t) from the fillet's
    centre is moved along that line to max(s, t) / |(s, t)| of its distance, which
    sends the square onto the quarter disk of radius e: its two inner sides stay put
    (the fillet meets the side and the end face tangentially) and the outer two, the
    sharp corner's, land on the arc. Everywhere else the vertices are unchanged."""
    x = np.array(vertices, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    rho = np.hypot(x[:, 0] - c[0], x[:, 1] - c[1])
    s = rho - (radius - edge_radius)
    for end, toward in ((c[2] - 0.5 * height, 1.0), (c[2] + 0.5 * height, -1.0)):
        t = edge_radius - toward * (x[:, 2] - end)  # how far into the rim's band along z
        corner = (s > 0.0) & (t > 0.0)
        if not corner.any():
            continue
        sc, tc = s[corner], t[corner]
        shrink = np.maximum(sc, tc) / np.hypot(sc, tc)
        new_rho = radius - edge_radius + sc * shrink
        scale = new_rho / rho[corner]
        x[corner, 0] = c[0] + (x[corner, 0] - c[0]) * scale
        x[corner, 1] = c[1] + (x[corner, 1] - c[1]) * scale
        x[corner, 2] = end + toward * (edge_radius - tc * shrink)
        rho[corner], s[corner] = new_rho, new_rho - (radius - edge_radius)
    return x


# -- ellipsoid ---------------------------------------------------------------------
def ellipsoid(
    semi_axes,
    spacing: float,
    material: Material,
    *,
    center=(0.0, 0.0, 0.0),
    shell_layers: int | None = None,
    shell_thickness: float | None = None,
    mapping: str = "concentric",
    name: str = "ellipsoid",
    device=None,
    neighbourhood: int = DEFAULT_NEIGHBOURHOOD,
) -> Body:
    """A solid ellipsoid, or a closed ellipsoidal shell (a fluid-filled expander).

    semi_axes: (a, b, c) [m] along x, y, z
    spacing: target lattice spacing [m]; each semi-axis gets a whole number of cells
        (na, nb, nc), so the cells stay near-cubic on an elongated ellipsoid
    material: its Material
    center: (cx, cy, cz) [m]
    shell_layers: None for a solid; a positive integer (1 or 2 in practice) for a
        shell that many cells thick
    shell_thickness: [m], shell only; default shell_layers * spacing. Its inner
        surface is the ellipsoid of semi-axes (a - t, b - t, c - t), which must stay
        positive. That is not an offset surface: the wall is exactly t thick at the
        axes and thinner between them when the semi-axes differ, and the wall's
        volume is exactly 4/3 pi (abc - (a-t)(b-t)(c-t)).
    mapping: "concentric" (default) or "elliptical", see ``cube_to_ball``; solid only
        (a shell's vertices are the same for both)

    Solid: a (2na x 2nb x 2nc) grid on [-1, 1]^3 is sent onto the ball by
    ``cube_to_ball`` and scaled by (a, b, c).
    Shell: the boundary points of that grid, mapped onto the sphere, give a cube-sphere
    surface grid; layer k of the shell lies on the ellipsoid of semi-axes reduced by
    k * t / shell_layers and hex cells join consecutive layers. The body's surface then
    has two components: the outer one facing out and the inner one facing the cavity.

    vertex_sets: "outer" (outer surface), "inner" (inner surface, shell only),
    "bottom_half" (vertices with z below cz). A shell body also carries
    ``inner_surface_triangles_np`` (int32 (T, 3), numpy) and ``inner_surface_triangles``
    (the same as a Warp array on the body's device): the cavity's boundary oriented
    so that ``signed_volume`` gives the POSITIVE cavity volume (normals point out of
    the cavity, into the wall), and ``shell_thickness`` [m]. See ``cavity_triangles``
    and ``cavity_volume``.
    """
    name = _check_common(name, neighbourhood, device)
    axes = _checks.vector3(f"{name}: semi_axes", semi_axes)
    for label, v in zip("abc", axes):
        _checks.positive(f"{name}: semi_axes {label}", v)
    _check_material(f"{name}: material", material)
    cen = _checks.vector3(f"{name}: center", center)
    _check_mapping(name, mapping)
    h = _check_spacing(name, spacing, {f"semi-axis {k}": float(v) for k, v in zip("abc", axes)})
    if shell_layers is None:
        if shell_thickness is not None:
            raise ValueError(f"{name}: shell_thickness needs shell_layers (a solid has no wall), "
                             f"got shell_thickness={shell_thickness!r} with shell_layers=None")
    else:
        layers = _checks.positive_int(f"{name}: shell_layers", shell_layers)
        if shell_thickness is None:
            t = layers * h
            label = f"shell_thickness (default shell_layers * spacing = {t!r} m)"
        else:
            t = _checks.positive(f"{name}: shell_thickness", shell_thickness)
            label = "shell_thickness"
        if t >= float(axes.min()):
            raise ValueError(f"{name}: {label} must be below the smallest semi-axis ({float(axes.min())!r} m) "
                             f"so the cavity keeps a positive size, got {t!r}")

    counts = [cells_along(float(v), h) for v in axes]
    na, nb, nc = counts
    shape = (2 * na, 2 * nb, 2 * nc)
    ids = _grid_ids(shape)
    kk, jj, ii = np.meshgrid(*(np.arange(s + 1) for s in shape[::-1]), indexing="ij")
    param = np.stack([ii.ravel() / na - 1.0, jj.ravel() / nb - 1.0, kk.ravel() / nc - 1.0], axis=1)
    below = (kk.ravel() < nc)
    on_boundary = ((ii == 0) | (ii == shape[0]) | (jj == 0) | (jj == shape[1])
                   | (kk == 0) | (kk == shape[2])).ravel()
    unit = cube_to_ball(param, mapping)
    # The grid's outer layer lands on the sphere up to rounding; snap it so that every
    # boundary vertex is exactly on the analytic surface.
    unit[on_boundary] /= np.linalg.norm(unit[on_boundary], axis=1, keepdims=True)
    lattice_h = min(float(v) / n for v, n in zip(axes, counts))

    if shell_layers is None:
        vertices = cen + unit * axes
        cells = _grid_cells(shape)
        vertex_sets = {"outer": np.flatnonzero(on_boundary), "bottom_half": np.flatnonzero(below)}
        return _build(vertices, cells, [material], None, vertex_sets=vertex_sets, spacing=lattice_h,
                      name=name, device=device, neighbourhood=neighbourhood)

    # Shell: number the boundary points of the grid 0..B-1 and extrude them inward.
    surf = np.flatnonzero(on_boundary)
    compact = np.full(ids.size, -1, dtype=np.int64)
    compact[surf] = np.arange(len(surf))
    nbnd = len(surf)
    quads = []
    for axis in range(3):
        e, f = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            # (e, f, +axis) is right-handed; on the low side the outward normal is
            # -axis, so (f, e, -axis) keeps the quad counter-clockwise seen from outside.
            u_ax, v_ax = (e, f) if side == 1 else (f, e)
            idx = [slice(None)] * 3
            idx[2 - axis] = -1 if side == 1 else 0  # ids is indexed (k, j, i)
            face = ids[tuple(idx)]  # remaining dims are the other two axes, in (k, j, i) order
            remaining = [a for a in (2, 1, 0) if a != axis]  # grid axis of face dims 0 and 1
            face = np.transpose(face, (remaining.index(u_ax), remaining.index(v_ax)))
            q = np.stack([face[:-1, :-1], face[1:, :-1], face[:-1, 1:], face[1:, 1:]], axis=-1)
            quads.append(q.reshape(-1, 4))
    quads = compact[np.concatenate(quads)]  # (Q, 4) in bit order (du, dv), cube-surface numbering

    dt = t / layers
    vertices = np.concatenate([cen + unit[surf] * (axes - k * dt) for k in range(layers + 1)])
    cell_list = []
    for k in range(layers):
        outer, inner = k * nbnd, (k + 1) * nbnd
        # Bit 2 is the outward direction of the cell's parameter cube: inner layer first.
        cell_list.append(np.concatenate([quads + inner, quads + outer], axis=1))
    cells = np.concatenate(cell_list)
    below_s = np.tile(below[surf], layers + 1)
    vertex_sets = {
        "outer": np.arange(nbnd),
        "inner": np.arange(layers * nbnd, (layers + 1) * nbnd),
        "bottom_half": np.flatnonzero(below_s),
    }
    body = _build(vertices, cells, [material], None, vertex_sets=vertex_sets, spacing=min(lattice_h, dt),
                  name=name, device=device, neighbourhood=neighbourhood)
    inner_mask = np.zeros(body.num_vertices, dtype=bool)
    inner_mask[body.vertex_sets["inner"]] = True
    tris = body.surface_triangles_np
    on_inner = inner_mask[tris].all(axis=1)
    # The body's surface faces out of the solid, i.e. into the cavity there; reversed,
    # the cavity's boundary faces out of the cavity and its divergence volume is positive.
    cavity = np.ascontiguousarray(tris[on_inner][:, ::-1]).astype(np.int32)
    body.inner_surface_triangles_np = cavity
    import warp as wp  # the Body already imported it; no kernel is compiled here

    body.inner_surface_triangles = wp.array(cavity, dtype=wp.int32, device=body.device)
    body.shell_thickness = t
    return body


def cavity_triangles(body: Body) -> np.ndarray:
    """The cavity boundary of a shell body, int32 (T, 3), oriented out of the cavity.

    ``signed_volume(positions, cavity_triangles(body))`` is the positive cavity volume
    [m^3]; the triangles' normals point from the fluid into the wall, so an internal
    pressure p [Pa] pushes each triangle's vertices along its normal.
    """
    tris = getattr(body, "inner_surface_triangles_np", None)
    if tris is None:
        raise ValueError(f"body must be a shell built by voxcol.lattice.ellipsoid(shell_layers=...), "
                         f"got {body!r} without a cavity")
    return tris


def cavity_volume(body: Body, positions=None) -> float:
    """Cavity volume [m^3] of a shell body at ``positions`` [m] (default: current)."""
    tris = cavity_triangles(body)
    x = body.positions.numpy() if positions is None else positions
    return signed_volume(np.asarray(x, dtype=np.float64), tris)
