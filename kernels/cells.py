"""Volume stiffness of hexahedral cells: the term that lets a lattice resist volume
change beyond what its central springs can (raising its Poisson ratio above 1/4)
and keeps cells from folding inside out under deep compression.

A cell of rest volume V0 and volumetric modulus K [Pa] stores

    U = K * V0 * (V/V0 - 1)^2 / 2,    f_i = -K * (V/V0 - 1) * dV/dx_i,

with V the sum of the 6 tetrahedra of the cell's Kuhn split along its diagonal 0-7
(bit-ordered corners), exact for any cell with planar faces. ``cell_rule`` gives the
force, the implicit integrator's Jacobian data and the energy from one evaluation of
``cell_volume_gradient``; ``cell_volume_hessian_product`` is that gradient's derivative.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

# The 6 positively oriented tetrahedra of the split, as local corners (host code reads
# this tuple, kernels the constant).
KUHN_TETS = ((0, 1, 3, 7), (0, 1, 7, 5), (0, 2, 7, 3), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 7, 6))
KUHN = wp.constant(wp.types.matrix(shape=(6, 4), dtype=wp.int32)(*[k for tet in KUHN_TETS for k in tet]))

mat83 = wp.types.matrix(shape=(8, 3), dtype=float)  # one vec3 row per corner


@wp.struct
class Cells:
    """The hexahedral cells of one body, passed to kernels as one argument."""

    corners: wp.array2d(dtype=wp.int32)  # (C, 8) vertex indices, bit order
    rest_volume: wp.array(dtype=float)  # V0 [m^3]
    modulus: wp.array(dtype=float)  # K [Pa]


@wp.func
def cell_positions(corners: wp.array2d(dtype=wp.int32), c: int, x: wp.array(dtype=wp.vec3)) -> mat83:
    """The 8 corner rows of ``x`` [m] of cell c, loaded once."""
    p = mat83()
    for i in range(8):
        p[i] = x[corners[c, i]]
    return p


@wp.func
def add_tet(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Volume gradient of tet (a, b, c, d) times 6, per corner b, c, d (a gets minus their sum)."""
    eb = b - a
    ec = c - a
    ed = d - a
    return wp.cross(ec, ed), wp.cross(ed, eb), wp.cross(eb, ec)


@wp.func
def cell_volume_gradient(p: mat83):
    """(V, G) of a cell with corners ``p`` [m]: its volume V [m^3] and G, row i
    = 6 dV/dx_i [m^2] (the tetrahedra's 1/6 is left to the caller, to fold into its
    own factor). The rows sum to zero: a translation keeps the volume."""
    g = mat83()
    for t in range(6):
        b = KUHN[t, 1]
        c = KUHN[t, 2]
        d = KUHN[t, 3]
        gb, gc, gd = add_tet(p[0], p[b], p[c], p[d])
        g[b] = g[b] + gb
        g[c] = g[c] + gc
        g[d] = g[d] + gd
    # A tet's volume is linear in each corner: 6 V = sum over b, c, d of g . (x - p0).
    v6 = wp.dot(g[1], p[1] - p[0]) + wp.dot(g[2], p[2] - p[0]) + wp.dot(g[3], p[3] - p[0]) + wp.dot(g[4], p[4] - p[0])
    v6 += wp.dot(g[5], p[5] - p[0]) + wp.dot(g[6], p[6] - p[0]) + wp.dot(g[7], p[7] - p[0])
    g[0] = -(g[1] + g[2] + g[3] + g[4] + g[5] + g[6] + g[7])
    # Each tet's 6V counts once per corner (3 of them) in that sum.
    return v6 / 18.0, g


@wp.func
def cell_rule(p: mat83, rest_volume: float, modulus: float):
    """The volume term of a cell with corners ``p`` [m], for the force, the Jacobian
    and the energy alike: (G, P, U) with G = 6 dV/dx (``cell_volume_gradient``), the
    term's pressure P = K (V/V0 - 1) [Pa] and its energy U = K V0 (V/V0 - 1)^2 / 2 [J].

    The force on corner i is -P dV/dx_i = -P G_i / 6; the Hessian of U is
    (K/V0) g g^T + P d2V/dx2 with g = dV/dx (``voxcol.kernels.implicit``).
    """
    volume, g = cell_volume_gradient(p)
    r = volume / rest_volume - 1.0
    return g, modulus * r, 0.5 * modulus * rest_volume * r * r


@wp.func
def cell_volume_hessian_product(p: mat83, q: mat83) -> mat83:
    """6 (d2V/dx2) q of a cell with corners ``p`` [m] along ``q`` (one row per
    corner): the derivative of ``cell_volume_gradient``'s G at p along q."""
    h = mat83()
    for t in range(6):
        a = KUHN[t, 0]
        b = KUHN[t, 1]
        c = KUHN[t, 2]
        d = KUHN[t, 3]
        e1 = p[b] - p[a]
        e2 = p[c] - p[a]
        e3 = p[d] - p[a]
        q1 = q[b] - q[a]
        q2 = q[c] - q[a]
        q3 = q[d] - q[a]
        h1 = wp.cross(q2, e3) + wp.cross(e2, q3)
        h2 = wp.cross(q3, e1) + wp.cross(e3, q1)
        h3 = wp.cross(q1, e2) + wp.cross(e1, q2)
        h[b] = h[b] + h1
        h[c] = h[c] + h2
        h[d] = h[d] + h3
        h[a] = h[a] - (h1 + h2 + h3)
    return h


@wp.kernel
def accumulate_cell_volume_forces(
    cells: Cells,
    positions: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
):
    """Adds each cell's volume-restoring force [N] into its corners (8 atomic adds a
    cell: the gradient is gathered per corner, not per tetrahedron)."""
    c = wp.tid()
    g, pressure, energy = cell_rule(cell_positions(cells.corners, c, positions), cells.rest_volume[c],
                                    cells.modulus[c])
    s = -pressure / 6.0
    for i in range(8):
        wp.atomic_add(forces, cells.corners[c, i], s * g[i])


@wp.kernel
def cell_energies(cells: Cells, positions: wp.array(dtype=wp.vec3), energy: wp.array(dtype=float)):
    """Volume energy [J] of every cell."""
    c = wp.tid()
    g, pressure, u = cell_rule(cell_positions(cells.corners, c, positions), cells.rest_volume[c], cells.modulus[c])
    energy[c] = u
