"""Kernels of the implicit solver's multigrid preconditioner (``voxcol.implicit.multigrid``).

The fine matrix cm M + ck K + cc C is written as COO triplets of 3x3 blocks from the
same Jacobian data as the matrix-free product (``voxcol.kernels.implicit``): a spring
four blocks, a cell 64, a contact slot 16, the mass one per vertex. Entries that touch
a constrained vertex (mask 0) are written as zero blocks, so the matrix is the free
block of the system with the mass alone on a constrained vertex's diagonal. The
V-cycle runs on block-sparse rows (``offsets``, ``columns``, ``values`` of a
``warp.sparse.BsrMatrix``), one thread per row, deterministic. Kept in their own
module: only runs that ask for the multigrid compile them.
"""

import warp as wp

from .cg import RR, RZ_NEW, cg_step_vertex
from .implicit import ContactJac, block, hess_block

wp.set_module_options({"enable_backward": False})


# -- the fine matrix as triplets -------------------------------------------------------
@wp.kernel
def mass_triplets(mass: wp.array(dtype=float), mask: wp.array(dtype=float), cm: float,
                  rows: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33)):
    """One diagonal block a vertex: cm m I (a constrained one: I, its rows carry nothing else)."""
    i = wp.tid()
    rows[i] = i
    cols[i] = i
    if mask[i] != 0.0:
        vals[i] = (cm * mass[i]) * wp.identity(n=3, dtype=float)
    else:
        vals[i] = wp.identity(n=3, dtype=float)


@wp.func
def put(k: int, r: int, c: int, m: wp.mat33, keep: float, rows: wp.array(dtype=wp.int32),
        cols: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33)):
    rows[k] = r
    cols[k] = c
    vals[k] = keep * m


@wp.kernel
def spring_triplets(pairs: wp.array(dtype=wp.vec2i), n: wp.array(dtype=wp.vec3), ks: wp.array(dtype=float),
                    kg: wp.array(dtype=float), c: wp.array(dtype=float), mask: wp.array(dtype=float), ck: float,
                    cc: float, base: int, rows: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32),
                    vals: wp.array(dtype=wp.mat33), first: int):
    """The spring's blocks +B on (i, i), (j, j) and -B on (i, j), (j, i) (springs from
    ``first``: each writes its own four triplets, so any split gives the same)."""
    t = wp.tid() + first
    ij = pairs[t]
    i = ij[0]
    j = ij[1]
    m = block(n[t], ck * ks[t] + cc * c[t], ck * kg[t])
    fi = wp.where(mask[i] != 0.0, 1.0, 0.0)
    fj = wp.where(mask[j] != 0.0, 1.0, 0.0)
    k = base + 4 * t
    put(k, i, i, m, fi, rows, cols, vals)
    put(k + 1, j, j, m, fj, rows, cols, vals)
    put(k + 2, i, j, -m, fi * fj, rows, cols, vals)
    put(k + 3, j, i, -m, fi * fj, rows, cols, vals)


@wp.kernel
def cell_triplets(corners: wp.array2d(dtype=wp.int32), grad: wp.array2d(dtype=wp.vec3), kv: wp.array(dtype=float),
                  mask: wp.array(dtype=float), ck: float, base: int, rows: wp.array(dtype=wp.int32),
                  cols: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33), first: int):
    """ck (K/V0) g_a g_b^T for every pair of the cell's corners (the PSD part the
    operator keeps; cells from ``first``, each its own 64 triplets)."""
    cell = wp.tid() + first
    k = ck * kv[cell]
    for a in range(8):
        ia = corners[cell, a]
        fa = wp.where(mask[ia] != 0.0, 1.0, 0.0)
        for b in range(8):
            ib = corners[cell, b]
            fb = wp.where(mask[ib] != 0.0, 1.0, 0.0)
            put(base + 64 * cell + 8 * a + b, ia, ib, k * wp.outer(grad[cell, a], grad[cell, b]), fa * fb,
                rows, cols, vals)


@wp.kernel
def contact_triplets(jac: ContactJac, mask: wp.array(dtype=float), ck: float, cc: float, base: int,
                     rows: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33)):
    """A slot acts on u = p_b - sum_k w_k p_k: its block times (1, -w_1, -w_2, -w_3)
    products on the 16 pairs of its vertices (zero blocks on (0, 0) where unused),
    plus ck times its stiffness blocks where it is ``full``."""
    t = wp.tid()
    idx = jac.idx[t]
    w = jac.w[t]
    m = block(jac.n[t], ck * jac.kn[t] + cc * jac.cn[t], ck * jac.kt[t] + cc * jac.cf[t])
    coef = wp.vec4(1.0, -w[0], -w[1], -w[2])
    active = idx[0] >= 0
    full = active and jac.full[t] != 0
    for a in range(4):
        for b in range(4):
            r = int(0)
            c = int(0)
            live = float(0.0)
            if active and idx[a] >= 0 and idx[b] >= 0:
                r = idx[a]
                c = idx[b]
                if mask[r] != 0.0 and mask[c] != 0.0:
                    live = 1.0
            if full:
                put(base + 16 * t + 4 * a + b, r, c, (coef[a] * coef[b]) * m + ck * hess_block(jac, t, a, b), live,
                    rows, cols, vals)
            else:
                put(base + 16 * t + 4 * a + b, r, c, m, live * coef[a] * coef[b], rows, cols, vals)


@wp.kernel
def scatter_blocks(index: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33), out: wp.array(dtype=wp.mat33)):
    """out[index[k]] += vals[k]: triplets summed into their compacted blocks."""
    k = wp.tid()
    wp.atomic_add(out, index[k], vals[k])


@wp.kernel
def sum_blocks(ends: wp.array(dtype=wp.int32), src: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33),
               out: wp.array(dtype=wp.mat33), first: int):
    """out[k] = the sum of vals[src[e]] over e in [ends[k-1], ends[k]) from zero, in that
    order (rows from ``first``): ``scatter_blocks`` as a gather, with each block's
    triplets listed in ascending order it adds them as the sequential scatter does,
    bit for bit, and splits over threads by blocks."""
    k = wp.tid() + first
    start = int(0)
    if k > 0:
        start = ends[k - 1]
    s = wp.mat33(0.0)
    for e in range(start, ends[k]):
        s = s + vals[src[e]]
    out[k] = s


@wp.kernel
def nonzero_blocks(vals: wp.array(dtype=wp.mat33), base: int, flags: wp.array(dtype=wp.int32)):
    """flags[k] = 1 where block base + k has an entry != 0 (NaN counts), else 0."""
    k = wp.tid()
    m = vals[base + k]
    f = int(0)
    for i in range(3):
        for j in range(3):
            if not (m[i, j] == 0.0):
                f = 1
    flags[k] = f


@wp.kernel
def gather_blocks(index: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33), out: wp.array(dtype=wp.mat33),
                  first: int):
    """out[k] = vals[index[k]]: a subset of blocks, compacted (k from ``first``)."""
    k = wp.tid() + first
    out[k] = vals[index[k]]


@wp.kernel
def place_blocks(position: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.mat33), out: wp.array(dtype=wp.mat33),
                 first: int):
    """out[position[k]] = vals[k]: a part's blocks into their places in a merged pattern
    (k from ``first``; positions are distinct, so any split writes the same)."""
    k = wp.tid() + first
    out[position[k]] = vals[k]


@wp.kernel
def galerkin_gather(ends: wp.array(dtype=wp.int32), src: wp.array(dtype=wp.int32), weight: wp.array(dtype=float),
                    vals: wp.array(dtype=wp.mat33), out: wp.array(dtype=wp.mat33), first: int):
    """Coarse block k = sum of weight[e] vals[src[e]] over its entries e in [ends[k-1], ends[k]):
    a Galerkin product R A P through its fixed map, one thread a coarse block (rows from
    ``first``), the entries summed in the map's order."""
    k = wp.tid() + first
    start = int(0)
    if k > 0:
        start = ends[k - 1]
    s = wp.mat33(0.0)
    for e in range(start, ends[k]):
        s = s + weight[e] * vals[src[e]]
    out[k] = s


# -- per-level work on block-sparse rows -------------------------------------------------
@wp.kernel
def l1_inverse(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
               values: wp.array(dtype=wp.mat33), dinv: wp.array(dtype=wp.mat33), first: int):
    """The l1 block-Jacobi smoother (Baker, Falgout, Kolev, Yang 2011): the inverse of
    A_ii + sum_{j != i} |A_ij|_F I. D_l1 - A is positive semi-definite (each pair i, j
    adds |A_ij| (|x_i|^2 + |x_j|^2) - 2 x_i.A_ij x_j >= 0), so the smoother converges
    in the A-norm with no eigenvalue estimate and the V-cycle is SPD (rows from
    ``first``)."""
    i = wp.tid() + first
    d = wp.mat33(0.0)
    off = float(0.0)
    for k in range(offsets[i], offsets[i + 1]):
        a = values[k]
        if columns[k] == i:
            d = d + a
        else:
            off += wp.sqrt(wp.ddot(a, a))
    d = 0.5 * (d + wp.transpose(d)) + off * wp.identity(n=3, dtype=float)
    dinv[i] = wp.inverse(d)


@wp.func
def row_product(i: int, offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                values: wp.array(dtype=wp.mat33), x: wp.array(dtype=wp.vec3)) -> wp.vec3:
    s = wp.vec3(0.0)
    for k in range(offsets[i], offsets[i + 1]):
        s = s + values[k] * x[columns[k]]
    return s


@wp.kernel
def bsr_product(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                values: wp.array(dtype=wp.mat33), x: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3), first: int):
    """y = A x (the restriction R = P^T, stored as its own matrix)."""
    i = wp.tid() + first
    y[i] = row_product(i, offsets, columns, values, x)


@wp.kernel
def bsr_product_add(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                    values: wp.array(dtype=wp.mat33), x: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3),
                    first: int):
    """y += A x (the prolongation of the coarse correction)."""
    i = wp.tid() + first
    y[i] = y[i] + row_product(i, offsets, columns, values, x)


@wp.kernel
def bsr_residual(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                 values: wp.array(dtype=wp.mat33), x: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3),
                 out: wp.array(dtype=wp.vec3), first: int):
    """out = b - A x."""
    i = wp.tid() + first
    out[i] = b[i] - row_product(i, offsets, columns, values, x)


@wp.kernel
def jacobi_start(dinv: wp.array(dtype=wp.mat33), b: wp.array(dtype=wp.vec3), x: wp.array(dtype=wp.vec3), first: int):
    """x = D^-1 b: a smoothing sweep from x = 0."""
    i = wp.tid() + first
    x[i] = dinv[i] * b[i]


@wp.kernel
def jacobi_sweep(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                 values: wp.array(dtype=wp.mat33), dinv: wp.array(dtype=wp.mat33), b: wp.array(dtype=wp.vec3),
                 x: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3), first: int):
    """out = x + D^-1 (b - A x) (out is not x: Jacobi reads the old iterate)."""
    i = wp.tid() + first
    out[i] = x[i] + dinv[i] * (b[i] - row_product(i, offsets, columns, values, x))


@wp.kernel
def dense_solve(inverse: wp.array2d(dtype=float), rc: wp.array(dtype=wp.vec3), ec: wp.array(dtype=wp.vec3)):
    """ec = A_c^-1 rc at the coarsest level, one node (three rows) per thread."""
    node = wp.tid()
    e = wp.vec3(0.0)
    for k in range(3):
        s = float(0.0)
        row = 3 * node + k
        for col in range(rc.shape[0]):
            s += inverse[row, 3 * col] * rc[col][0] + inverse[row, 3 * col + 1] * rc[col][1] \
                + inverse[row, 3 * col + 2] * rc[col][2]
        e[k] = s
    ec[node] = e


# -- the CG iteration around it ---------------------------------------------------------
@wp.kernel
def cg_update_residual(p: wp.array(dtype=wp.vec3), ap: wp.array(dtype=wp.vec3), sc: wp.array(dtype=float),
                       x: wp.array(dtype=wp.vec3), r: wp.array(dtype=wp.vec3)):
    """alpha = r.z / p.Ap; x += alpha p; r -= alpha Ap; r.r into sc[RR] (z comes from
    the V-cycle)."""
    ri = cg_step_vertex(wp.tid(), p, ap, sc, x, r)
    wp.atomic_add(sc, RR, wp.dot(ri, ri))


@wp.kernel
def cg_update_residual_smooth(p: wp.array(dtype=wp.vec3), ap: wp.array(dtype=wp.vec3), sc: wp.array(dtype=float),
                              x: wp.array(dtype=wp.vec3), r: wp.array(dtype=wp.vec3),
                              dinv: wp.array(dtype=wp.mat33), x0: wp.array(dtype=wp.vec3)):
    """``cg_update_residual`` and the V-cycle's first smoothing step x0 = D^-1 r
    (``jacobi_start`` on the finest level) at the same vertex: one pass instead of two,
    the same numbers."""
    i = wp.tid()
    ri = cg_step_vertex(i, p, ap, sc, x, r)
    wp.atomic_add(sc, RR, wp.dot(ri, ri))
    x0[i] = dinv[i] * ri


@wp.kernel
def clear_rz(sc: wp.array(dtype=float)):
    sc[RZ_NEW] = 0.0


@wp.kernel
def rz_dot(r: wp.array(dtype=wp.vec3), z: wp.array(dtype=wp.vec3), sc: wp.array(dtype=float)):
    """r.z into sc[RZ_NEW]."""
    i = wp.tid()
    wp.atomic_add(sc, RZ_NEW, wp.dot(r[i], z[i]))
