"""A geometric multigrid V-cycle as the CG's preconditioner.

Levels (built once from the rest shape, again when a vertex is freed or constrained):
level 0 is the lattice's vertices; level l + 1 the nodes of a background grid of
spacing 2^(l+1) h per body (h the body's lattice spacing, one origin for all levels,
so the grids nest), and P_l interpolates trilinearly from level l + 1 to level l at
the rest positions of level l's nodes. Trilinear interpolation reproduces every
linear displacement field, so the six rigid modes (and the uniform strains) are in
every coarse space exactly, with three unknowns a node: rotations come for free
rather than as three more unknowns an aggregate. Built on rest positions alone, it
takes the slabs, the mapped shells (cube -> ball) and the meshes' lattices alike.
Constrained vertices have empty rows of P_0.

Galerkin operators A_{l+1} = R_l A_l P_l (R_l = P_l^T, stored), from the fine matrix
written as block triplets of the operator's Jacobian data (``voxcol.kernels.multigrid``).
Each level is kept as two parts, merged for the cycle: the elastic part (mass, springs,
cells), whose pattern is fixed, goes down through maps found once from the sparsity
(``GalerkinMap``, summed by a kernel split over the threads); the contacts' part, a few
hundred blocks, through maps found at each rebuild. Down to at most
``max_coarse_unknowns``, where the matrix (with the rank-one fill terms' k (R g)(R g)^T
added by Sherman-Morrison) is inverted densely through its Cholesky factor. The
cycle's row kernels are split over the operator's threads by rows (each row one
thread's: the same result for any split).
Smoother: l1 block Jacobi (SPD and convergent with no eigenvalue estimate), ``sweeps``
before and as many after, so the V-cycle is a symmetric positive definite operator,
as CG needs. The numbers are rebuilt when the system's coefficients change, every
``refresh`` ``step()`` calls, and at every Newton iterate of a quasi-static load step
(``rebuild_each_iterate``); the coarsest level's rank-one fill part at every
assembly. A stale hierarchy is still an SPD preconditioner, a weaker one.

Left out of the levels (each keeps the preconditioner SPD): the fill pressure's
rank-one part below the coarsest level, and the cells' indefinite part when the
operator is not ``psd``.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp
import warp.sparse as wps
from threadpoolctl import ThreadpoolController

from ..kernels import cg as cgk
from ..kernels import multigrid as mgk
from ..kernels import transfer as tk
from .coarse import RebuildSchedule


def trilinear_prolongation(positions: np.ndarray, spacing: float, origin: np.ndarray):
    """(rows, cols, weights, coarse positions) of the trilinear interpolation from the
    nodes of a grid of ``spacing`` [m] at ``origin`` [m] to ``positions`` (k, 3) [m]:
    the 8 corners of each point's grid cell, zero weights left out."""
    q = (positions - origin) / spacing
    # float32 rest positions sit up to ~1e-6 of a spacing off the grid: snapped, a
    # lattice vertex on a coarse node takes that node alone (a stray 1e-7 weight on
    # its neighbours would widen every coarse stencil).
    q = np.where(np.abs(q - np.round(q)) < 1e-4, np.round(q), q)
    cell = np.floor(q).astype(np.int64)
    t = np.clip(q - cell, 0.0, 1.0)
    rows, keys, weights = [], [], []
    for corner in np.ndindex(2, 2, 2):
        d = np.array(corner)
        w = np.prod(np.where(d == 1, t, 1.0 - t), axis=1)
        keep = w > 0.0
        rows.append(np.flatnonzero(keep))
        keys.append(cell[keep] + d)
        weights.append(w[keep])
    rows, keys, weights = np.concatenate(rows), np.concatenate(keys), np.concatenate(weights)
    nodes, cols = np.unique(keys, axis=0, return_inverse=True)
    return rows, cols.reshape(-1), weights, origin + nodes * spacing


# A row kernel of fewer blocks than this runs on one thread: below it the fork-join
# (~10-20 us a launch) costs about what the second thread saves.
MIN_SPLIT_BLOCKS = 20000


def balanced_cuts(cumulative: np.ndarray, parts: int) -> list[int]:
    """Row cuts 0 = c_0 <= ... <= c_parts = n splitting rows by their cumulative cost
    (``cumulative``: n + 1 non-decreasing, e.g. BSR offsets) into equal shares."""
    cumulative = np.asarray(cumulative, dtype=np.float64)
    n = len(cumulative) - 1
    targets = cumulative[-1] * np.arange(1, parts) / parts
    inner = np.searchsorted(cumulative, targets, side="left").clip(0, n)
    return [0] + [int(c) for c in inner] + [n]


class BlockRows:
    """A block-sparse-row matrix of 3x3 blocks on a pattern given by its sorted keys
    ``row * ncol + col``: ``offsets`` (nrow + 1), ``columns``, ``values`` on the device,
    ``row_offsets`` the offsets on the host (the threads' split)."""

    def __init__(self, nrow: int, ncol: int, keys: np.ndarray, device):
        self.nrow, self.ncol, self.keys = int(nrow), int(ncol), keys
        rows = keys // ncol
        self.row_offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=nrow))]).astype(np.int32)
        self.offsets = wp.array(self.row_offsets, dtype=wp.int32, device=device)
        self.columns = wp.array((keys % ncol).astype(np.int32), dtype=wp.int32, device=device)
        self.values = wp.zeros(len(keys), dtype=wp.mat33, device=device)
        self.nnz = len(keys)


def _expand(off: np.ndarray, r: np.ndarray):
    """(item, entry) for every entry of a row-sorted CSR (row offsets ``off``) in each
    item's row r[item], in row order."""
    lens = off[r + 1] - off[r]
    item = np.repeat(np.arange(len(r)), lens)
    within = np.arange(len(item)) - np.repeat(np.cumsum(lens) - lens, lens)
    return item, np.repeat(off[r], lens) + within


def stable_order(keys: np.ndarray, bound: int) -> np.ndarray:
    """np.argsort(keys, kind="stable") for non-negative int64 keys below ``bound``: the
    keys made distinct as key * len + index and sorted by numpy's quicksort, which
    took 19-22 ms where the stable sort took 35-38 ms (300 000 keys); the stable sort
    where that product could overflow."""
    n = len(keys)
    if n == 0 or bound * n + n >= 2 ** 62:
        return np.argsort(keys, kind="stable")
    return np.argsort(keys * n + np.arange(n, dtype=np.int64))


def sorted_prolongation(p_rows, p_cols, p_weights, n_fine: int) -> tuple:
    """P's triplets in row order (stable) and its row offsets: (rows, cols, weights,
    offsets), what ``GalerkinMap`` expands a fine block's rows through."""
    order = np.argsort(p_rows, kind="stable")
    pr = p_rows[order]
    return pr, p_cols[order], p_weights[order], np.concatenate([[0], np.cumsum(np.bincount(pr, minlength=n_fine))])


class GalerkinMap:
    """R A P for A's blocks at (rows, cols) (in any order, repeats allowed) and the
    trilinear P given as triplets (p_rows, p_cols, p_weights), found once from the
    sparsity: coarse block k = sum of weight[e] A[src[e]] over e in [ends[k-1], ends[k])
    (``galerkin_gather``), every block (i, j) times the weights of P's rows i and j
    landing on (I, J) (about 12 a block on a lattice). ``keys``: the coarse blocks
    (row * n_coarse + col, sorted). Entries are summed in the order they are generated
    (rows of P in order), so a product is the same whichever threads run it."""

    def __init__(self, rows, cols, p_rows, p_cols, p_weights, n_fine: int, n_coarse: int, device, p_sorted=None):
        pr, pc, pw, off = p_sorted if p_sorted is not None else sorted_prolongation(p_rows, p_cols, p_weights, n_fine)
        e1, a = _expand(off, np.asarray(rows, dtype=np.int64))
        e2, b = _expand(off, np.asarray(cols, dtype=np.int64)[e1])
        src, a = e1[e2], a[e2]
        keys = pc[a].astype(np.int64) * n_coarse + pc[b]
        order = stable_order(keys, int(n_coarse) ** 2)
        keys = keys[order]
        first = np.concatenate([[True], keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, bool)
        self.keys = keys[first]
        self.row_ends = np.concatenate([[0], np.flatnonzero(np.concatenate([first[1:], [True]])) + 1]) \
            if len(keys) else np.zeros(1, np.int64)
        self.n_coarse = int(n_coarse)
        self.ends = wp.array(self.row_ends[1:].astype(np.int32), dtype=wp.int32, device=device)
        self.src = wp.array(src[order].astype(np.int32), dtype=wp.int32, device=device)
        self.weight = wp.array((pw[a] * pw[b])[order].astype(np.float32), dtype=float, device=device)


def _triangular_inverse(lower: np.ndarray) -> np.ndarray:
    """The inverse of a lower-triangular matrix by halves: [[A, 0], [B, C]]^-1 =
    [[A^-1, 0], [-C^-1 B A^-1, C^-1]], the off-diagonal part a matrix product."""
    n = len(lower)
    if n <= 64:
        return np.linalg.inv(lower)
    h = n // 2
    top, bottom = _triangular_inverse(lower[:h, :h]), _triangular_inverse(lower[h:, h:])
    out = np.zeros_like(lower)
    out[:h, :h], out[h:, h:] = top, bottom
    out[h:, :h] = -bottom @ (lower[h:, :h] @ top)
    return out


_BLAS = None


def _one_blas_thread():
    """A context in which BLAS runs on one thread: on the shared CPU its threads spin
    for a core that the other runs hold (numpy's Cholesky of 594 unknowns took 0.85 s
    threaded in a load step, 0.025 s on one thread)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def spd_inverse(a: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive definite matrix through its Cholesky factor,
    a^-1 = L^-T L^-1, on one BLAS thread (at 594 unknowns 0.08 s against numpy's
    inverse's 0.11-0.17 s, both on one thread, loaded CPU); numpy's inverse where the
    factor fails (a matrix that rounding left indefinite)."""
    with _one_blas_thread():
        try:
            inverse_factor = _triangular_inverse(np.linalg.cholesky(a))
        except np.linalg.LinAlgError:
            return np.linalg.inv(a)
        return inverse_factor.T @ inverse_factor


def merge_layout(part_keys: list[np.ndarray]):
    """The union of sorted (or, past the first, any) key sets: (merged sorted keys,
    each part's positions in it)."""
    keys = part_keys[0]
    # searchsorted, not setdiff1d: numpy's in1d builds a table over the keys' range
    # (n^2 for a matrix, 0.29 s a merge at 23 565 rows)
    others = np.unique(np.concatenate(part_keys[1:])) if len(part_keys) > 1 else np.zeros(0, np.int64)
    at = np.searchsorted(keys, others).clip(0, max(len(keys) - 1, 0))
    extra = others[keys[at] != others] if len(keys) else others
    if len(extra):
        ins = np.searchsorted(keys, extra)  # the keys below each extra one (none is equal)
        merged = np.empty(len(keys) + len(extra), np.int64)
        # key i moves up by the extras below it, those inserted at or before i: a count,
        # where searchsorted(extra, keys) took 5-10 ms a merge at level 0 (452 000 keys)
        first_pos = np.arange(len(keys)) + np.cumsum(np.bincount(ins, minlength=len(keys) + 1))[: len(keys)]
        merged[first_pos] = keys
        merged[ins + np.arange(len(extra))] = extra
    else:
        merged, first_pos = keys, np.arange(len(keys))
    return merged, [first_pos] + [np.searchsorted(merged, k) for k in part_keys[1:]]


def _scalar_weights(a) -> wp.array:
    """The weights w of a BSR matrix whose every block is w I (the trilinear P and R),
    one float a block in its order (``voxcol.kernels.transfer``)."""
    v = a.values.numpy()[: a.nnz]
    w = v[:, 0, 0].copy()
    if not (np.array_equal(v, w[:, None, None] * np.eye(3, dtype=v.dtype)[None])):
        raise ValueError("a transfer block is not a multiple of the identity")
    return wp.array(w, dtype=float, device=a.values.device)


class _Level:
    """One level: its matrix ``a`` (``BlockRows``, after the first assembly), smoother ``dinv``, the
    prolongation ``p`` from the next level and restriction ``r`` (None at the
    coarsest), and its vectors: right-hand side ``b``, iterates ``x``, ``y``."""

    def __init__(self, size: int, device):
        self.size = size
        self.a = wps.bsr_zeros(size, size, wp.mat33, device=device)
        self.dinv = wp.zeros(size, dtype=wp.mat33, device=device)
        self.b = wp.zeros(size, dtype=wp.vec3, device=device)
        self.x = wp.zeros(size, dtype=wp.vec3, device=device)
        self.y = wp.zeros(size, dtype=wp.vec3, device=device)
        self.p = self.r = None
        self.p_weights = self.r_weights = None  # P's and R's blocks' weights (``_scalar_weights``)


class Multigrid(RebuildSchedule):
    """The V-cycle preconditioner of an ``Operator`` (its ``coarse_level``).

    max_unknowns: coarsest level's unknowns at most (a dense inverse); refresh:
    ``step()`` calls between rebuilds of the levels' matrices; sweeps: smoothing
    sweeps before and after the coarse correction.
    After ``update``: ``levels`` (``_Level``), ``sizes`` (nodes a level),
    ``inverse`` (the coarsest matrix's), ``rebuilds`` (numeric rebuilds so far) and
    ``rebuild_seconds`` (their wall time [s], summed).
    """

    replaces_jacobi = True
    # A load step rebuilds the levels at every Newton iterate: between iterates its
    # contacts come and go (2000 N/m each against a fat spring's ~8 N/m), and a V-cycle
    # built one iterate earlier left CG at its 200-iteration cap on implant_inflate
    # (1, 3, 6, 33 iterations rebuilt each time).
    rebuild_each_iterate = True

    def __init__(self, op, max_unknowns: int, refresh: int, sweeps: int = 1, max_levels: int = 8):
        super().__init__(refresh)
        self.op = op
        self.max_unknowns = int(max_unknowns)
        self.sweeps = int(sweeps)
        self.max_levels = int(max_levels)
        self.levels: list[_Level] = []
        self.mask = None
        self.rebuilds = 0
        self.rebuild_seconds = 0.0
        self.host_updates: list = []  # terms.RankOne, from the rank-one terms' coarse()
        self._triplets = None
        self._elastic = None
        self._elastic_sum = None  # (host ends, device ends, triplet order) of the elastic blocks' sum
        self._nonzero = None  # the contact slots' blocks' non-zero flags (``_contact_blocks``)
        self._version = 0  # bumped when the levels' matrices are replaced (``_ops``)
        self._cycle = {}  # started -> ((r, z, version, pool), recorded cycle) of the last ``_ops``
        self._maps = None  # the elastic parts' GalerkinMap a level, found once after build_levels
        self._p_sorted = []  # each level's P in row order (``sorted_prolongation``), with the maps
        self._prolongations = []  # P of each level as (rows, cols, weights)

    # -- when to rebuild ----------------------------------------------------------------
    def update(self, cm: float, ck: float, cc: float):
        """After the operator's assembly: new levels when a vertex was freed or
        constrained, new matrices when stale or the coefficients changed."""
        free = self.op.mask.numpy() > 0
        if not self.levels or not np.array_equal(free, self.mask):
            self.build_levels(free)
            self.stale = True
        if self.stale or self.key != (cm, ck, cc):
            self.assemble(cm, ck, cc)
            self.stale, self.key = False, (cm, ck, cc)
        elif self.op.rank_one_terms:  # the fill's coefficient moves with every iterate: its coarse part is cheap
            self.assemble_coarsest(cm, ck, cc)

    # -- topology -------------------------------------------------------------------------
    def build_levels(self, free: np.ndarray):
        """Grids of 2, 4, 8 ... lattice spacings per body until the unknowns fit."""
        op, d = self.op, self.op.device
        self.mask = free.copy()
        self.levels = [_Level(op.num_dofs, d)]
        self._maps, self._prolongations = None, []
        self._version += 1
        # Per body: its level-l node positions and their global index at that level.
        bodies = []
        for b in op.model.bodies:
            xr = b.rest_positions.numpy().astype(np.float64)
            ids = b.offset + np.arange(b.num_vertices)
            keep = free[ids]
            bodies.append((xr[keep], ids[keep], float(b.spacing), xr.min(axis=0)))
        for level in range(1, self.max_levels):
            rows, cols, weights, grown = [], [], [], []
            count = 0
            for x, ids, spacing, origin in bodies:
                if not len(x):
                    grown.append((x, ids, spacing, origin))
                    continue
                r, c, w, xc = trilinear_prolongation(x, spacing * 2 ** level, origin)
                rows.append(ids[r])
                cols.append(count + c)
                weights.append(w)
                grown.append((xc, count + np.arange(len(xc)), spacing, origin))
                count += len(xc)
            fine = self.levels[-1].size
            if not count or count >= 0.8 * (np.sum([len(b[0]) for b in bodies])):
                break  # no longer coarsening
            coarse = _Level(count, d)
            fine_level = self.levels[-1]
            self._prolongations.append((np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)))
            fine_level.p = wps.bsr_from_triplets(
                fine, count, wp.array(np.concatenate(rows).astype(np.int32), device=d),
                wp.array(np.concatenate(cols).astype(np.int32), device=d),
                wp.array((np.concatenate(weights)[:, None, None] * np.eye(3)).astype(np.float32), dtype=wp.mat33,
                         device=d))
            fine_level.r = wps.bsr_transposed(fine_level.p)
            fine_level.p_offsets = fine_level.p.offsets.numpy()[: fine + 1].copy()
            fine_level.r_offsets = fine_level.r.offsets.numpy()[: count + 1].copy()
            fine_level.p_weights = _scalar_weights(fine_level.p)
            fine_level.r_weights = _scalar_weights(fine_level.r)
            self.levels.append(coarse)
            bodies = grown
            if 3 * count <= self.max_unknowns:
                break
        self.sizes = [lv.size for lv in self.levels]
        m = 3 * self.levels[-1].size
        self.inverse = wp.zeros((m, m), dtype=float, device=d)

    # -- numbers ----------------------------------------------------------------------------
    def _elastic_map(self):
        """The mass, spring and cell triplets' layout is fixed: each one's block in
        their compacted sum (a quarter of the triplets: a cell's 64 fall on its
        springs' blocks), found once."""
        op, d, n = self.op, self.op.device, self.op.num_dofs
        m = op.model
        total = n + 4 * m.num_springs + 64 * m.num_cells
        rows, cols = wp.zeros(total, dtype=wp.int32, device=d), wp.zeros(total, dtype=wp.int32, device=d)
        vals = wp.zeros(total, dtype=wp.mat33, device=d)
        self._launch_elastic(1.0, 1.0, 1.0, rows, cols, vals)
        keys = rows.numpy().astype(np.int64) * n + cols.numpy()
        unique, index = np.unique(keys, return_inverse=True)
        index = index.reshape(-1)
        self._elastic = (rows, cols, vals, wp.array(index.astype(np.int32), dtype=wp.int32, device=d),
                         (unique // n).astype(np.int32), (unique % n).astype(np.int32))
        # The sum of the triplets into their blocks as a gather (``sum_blocks``): each
        # block's triplets in ascending order, as the sequential scatter adds them.
        ends = np.concatenate([[0], np.cumsum(np.bincount(index, minlength=len(unique)))])
        self._elastic_sum = (ends, wp.array(ends[1:].astype(np.int32), dtype=wp.int32, device=d),
                             wp.array(np.argsort(index, kind="stable").astype(np.int32), dtype=wp.int32, device=d))

    def _launch_elastic(self, cm, ck, cc, rows, cols, vals):
        op, d, n = self.op, self.op.device, self.op.num_dofs
        m, sj = op.model, op.spring_jac
        wp.launch(mgk.mass_triplets, dim=n, inputs=[op.mass, op.mask, cm, rows, cols, vals], device=d)
        # Each element writes its own triplets: split over the threads by triplets.
        if m.num_springs:
            self._row_kernel(mgk.spring_triplets, m.num_springs,
                             [m.springs.pairs, sj.n, sj.ks, sj.kg, sj.c, op.mask, ck, cc, n, rows, cols, vals], False,
                             weight=4)
        if m.num_cells:
            self._row_kernel(mgk.cell_triplets, m.num_cells,
                             [m.cells.corners, op.cell_grad, op.cell_kv, op.mask, ck, n + 4 * m.num_springs,
                              rows, cols, vals], False, weight=64)

    def _level_maps(self):
        """Each level's elastic part R A_el P through a map found once (level 1 from the
        fine elastic blocks, level l + 1 from level l's elastic pattern); the fine
        elastic pattern without the blocks a constrained vertex zeroes."""
        d, n = self.op.device, self.op.num_dofs
        unique_rows, unique_cols = self._elastic[4], self._elastic[5]
        free = self.mask
        kept = np.flatnonzero((free[unique_rows] & free[unique_cols]) | (unique_rows == unique_cols))
        self._fine_elastic = (unique_rows[kept].astype(np.int64) * n + unique_cols[kept],
                              wp.array(kept.astype(np.int32), dtype=wp.int32, device=d))
        maps, rows, cols = [], unique_rows, unique_cols
        self._p_sorted = []
        for k, (pr, pc, pw) in enumerate(self._prolongations):
            fine, coarse = self.levels[k].size, self.levels[k + 1].size
            self._p_sorted.append(sorted_prolongation(pr, pc, pw, fine))
            maps.append(GalerkinMap(rows, cols, pr, pc, pw, fine, coarse, d, p_sorted=self._p_sorted[-1]))
            rows, cols = maps[-1].keys // coarse, maps[-1].keys % coarse
        self._maps = maps

    def _row_kernel(self, kernel, row_offsets, args: list, record: bool, weight: int = 1):
        """``kernel`` over rows [0, n) (its last argument the first row), split over the
        operator's CPU threads by the rows' cost (``row_offsets``, n + 1; or the row
        count n, each row costing ``weight`` blocks): each row is computed by one thread
        alone, so the result is the same for any split. Run now, or returned as one
        callable of recorded launches."""
        op, d = self.op, self.op.device
        uniform = isinstance(row_offsets, (int, np.integer))
        n = int(row_offsets) if uniform else len(row_offsets) - 1
        cost = n * weight if uniform else row_offsets[-1]
        threads = op.threads if (d.is_cpu and cost >= MIN_SPLIT_BLOCKS) else 1
        if threads == 1:
            cuts = [0, n]
        elif uniform:
            cuts = [n * t // threads for t in range(threads + 1)]
        else:
            cuts = balanced_cuts(row_offsets, threads)
        launches = [wp.launch(kernel, dim=hi - lo, inputs=args + [lo], device=d, record_cmd=True).launch
                    if hi > lo else None for lo, hi in zip(cuts[:-1], cuts[1:])]
        if threads == 1:
            run = launches[0] or (lambda: None)
        else:
            pool = op.worker_pool()
            run = lambda: pool.run(launches)  # noqa: E731
        if not record:
            run()
            return None
        return run

    def _gather(self, m: GalerkinMap, vals, out):
        """out = the coarse blocks of ``m`` from the fine blocks ``vals``, now, split
        over the threads by coarse blocks (balanced by entries)."""
        self._row_kernel(mgk.galerkin_gather, m.row_ends, [m.ends, m.src, m.weight, vals, out], False)

    def fine_triplets(self, cm, ck, cc):
        """The fine matrix as (rows, cols, blocks) device arrays: the elastic blocks
        summed through the fixed map, then 16 blocks per contact slot."""
        op, d = self.op, self.op.device
        if self._elastic is None:
            self._elastic_map()
        rows_e, cols_e, vals_e, index, unique_rows, unique_cols = self._elastic
        u = len(unique_rows)
        total = u + 16 * op.num_slots
        if self._triplets is None or self._triplets[0].shape[0] != total:
            rows = np.zeros(total, np.int32)
            cols = np.zeros(total, np.int32)
            rows[:u], cols[:u] = unique_rows, unique_cols
            self._triplets = (wp.array(rows, dtype=wp.int32, device=d), wp.array(cols, dtype=wp.int32, device=d),
                              wp.zeros(total, dtype=wp.mat33, device=d))
        rows, cols, vals = self._triplets
        self._launch_elastic(cm, ck, cc, rows_e, cols_e, vals_e)
        # Every elastic block is written by the sum, every slot block by contact_triplets.
        ends, ends_d, src = self._elastic_sum
        self._row_kernel(mgk.sum_blocks, ends, [ends_d, src, vals_e, vals], False)
        if op.num_slots:
            wp.launch(mgk.contact_triplets, dim=op.num_slots, device=d,
                      inputs=[op.contact_jac, op.mask, ck, cc, u, rows, cols, vals])
        return rows, cols, vals

    def _contact_blocks(self, u: int):
        """The contact slots' non-zero blocks (rows, cols, device values), in slot order."""
        rows, cols, vals = self._triplets
        if rows.shape[0] == u:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), None
        d, count = self.op.device, rows.shape[0] - u
        # The non-zero test on the device: on the host, numpy's any over the 16 blocks a
        # slot (mostly empty) took 10 ms a rebuild on implant_inflate.
        if self._nonzero is None or self._nonzero.shape[0] != count:
            self._nonzero = wp.empty(count, dtype=wp.int32, device=d)
        wp.launch(mgk.nonzero_blocks, dim=count, inputs=[vals, u, self._nonzero], device=d)
        keep = np.flatnonzero(self._nonzero.numpy())
        if not len(keep):
            return np.zeros(0, np.int64), np.zeros(0, np.int64), None
        kept = wp.empty(len(keep), dtype=wp.mat33, device=d)
        wp.launch(mgk.gather_blocks, dim=len(keep), device=d,
                  inputs=[wp.array((keep + u).astype(np.int32), dtype=wp.int32, device=d), vals, kept, 0])
        return rows[u:].numpy()[keep].astype(np.int64), cols[u:].numpy()[keep].astype(np.int64), kept

    def _merged(self, level: int, parts: list) -> BlockRows:
        """A level's matrix from its parts [(sorted unique keys, device values)] with
        further parts [(keys in any order, device values)] added in their order."""
        d, size = self.op.device, self.levels[level].size
        merged_keys, positions = merge_layout([keys for keys, _ in parts])
        a = BlockRows(size, size, merged_keys, d)
        for k, ((keys, vals), pos) in enumerate(zip(parts, positions)):
            if not len(keys):
                continue
            index = wp.array(pos.astype(np.int32), dtype=wp.int32, device=d)
            if k == 0:  # distinct places: split over the threads
                self._row_kernel(mgk.place_blocks, len(keys), [index, vals, a.values], False)
            else:  # added in their order
                wp.launch(mgk.scatter_blocks, dim=len(keys), inputs=[index, vals, a.values], device=d)
        return a

    def assemble(self, cm, ck, cc):
        """Every level's matrix and smoother, and the coarsest inverse. Each level is its
        elastic part (the springs, cells and mass: a fixed pattern, R A P through the
        maps found once) and its contact part (a few hundred blocks at the fine level,
        through maps found at each rebuild), merged."""
        start = time.perf_counter()
        d, n = self.op.device, self.op.num_dofs
        vals = self.fine_triplets(cm, ck, cc)[2]
        if self._maps is None:
            self._level_maps()
        u = len(self._elastic[4])
        fine_keys, kept = self._fine_elastic
        kept_vals = wp.empty(len(fine_keys), dtype=wp.mat33, device=d)
        self._row_kernel(mgk.gather_blocks, len(fine_keys), [kept, vals, kept_vals], False)
        c_rows, c_cols, c_vals = self._contact_blocks(u)
        self.levels[0].a = self._merged(0, [(fine_keys, kept_vals), (c_rows * n + c_cols, c_vals)])
        elastic_vals = vals  # level 0's elastic blocks, the first u of the triplets
        for k, m in enumerate(self._maps):
            coarse = self.levels[k + 1].size
            e_next = wp.empty(len(m.keys), dtype=wp.mat33, device=d)
            self._gather(m, elastic_vals, e_next)
            parts = [(m.keys, e_next)]
            if len(c_rows):
                pr, pc, pw = self._prolongations[k]
                # P's sort is the same at every rebuild: found once (_level_maps)
                cm_ = GalerkinMap(c_rows, c_cols, pr, pc, pw, self.levels[k].size, coarse, d,
                                  p_sorted=self._p_sorted[k])
                c_next = wp.empty(len(cm_.keys), dtype=wp.mat33, device=d)
                self._gather(cm_, c_vals, c_next)
                c_rows, c_cols, c_vals = cm_.keys // coarse, cm_.keys % coarse, c_next
                parts.append((cm_.keys, c_next))
            self.levels[k + 1].a = self._merged(k + 1, parts)
            elastic_vals = e_next
        for level in self.levels:
            self._row_kernel(mgk.l1_inverse, level.a.row_offsets,  # each row its own: split by blocks
                             [level.a.offsets, level.a.columns, level.a.values, level.dinv], False)
        a = self._dense(self.levels[-1].a)
        self._coarsest_inverse = spd_inverse(0.5 * (a + a.T))
        self.assemble_coarsest(cm, ck, cc)
        self.rebuilds += 1
        self._version += 1  # new level matrices: a recorded cycle reads the old ones
        self.rebuild_seconds += time.perf_counter() - start

    def assemble_coarsest(self, cm, ck, cc):
        """The coarsest inverse, with the rank-one terms' k (R g)(R g)^T at the current
        state added to the last sparse rebuild's matrix: by Sherman-Morrison on that
        matrix's inverse, (A + k u u^T)^-1 = A^-1 - k w w^T / (1 + k u^T w), w = A^-1 u
        (A symmetric), O(n^2) where a new inversion is O(n^3) (0.2-0.5 s at 600
        unknowns on the loaded CPU, at every assembly)."""
        self.host_updates = []
        for term in self.op.rank_one_terms:
            term.coarse(self.op, cm, ck, cc)
        inverse = self._coarsest_inverse
        for update in self.host_updates:
            w = np.einsum("ij,j->i", inverse, update.vector)  # no BLAS threads (see _coarse_solve_op)
            k = update.coefficient
            inverse = inverse - (k / (1.0 + k * float(update.vector @ w))) * np.outer(w, w)
        self.inverse.assign(inverse.astype(np.float32))

    @staticmethod
    def _dense(a) -> np.ndarray:
        """A square BSR matrix of 3x3 blocks as a dense float64 array."""
        return Multigrid._dense_rect(a)

    @staticmethod
    def _dense_rect(a) -> np.ndarray:
        """A BSR matrix of 3x3 blocks as a dense float64 array."""
        n, m = a.nrow, a.ncol
        offsets, columns = a.offsets.numpy()[: n + 1], a.columns.numpy()
        values = a.values.numpy()
        out = np.zeros((n, 3, m, 3))
        rows = np.repeat(np.arange(n), np.diff(offsets))
        nnz = len(rows)
        out[rows, :, columns[:nnz], :] = values[:nnz].astype(np.float64)
        return out.reshape(3 * n, 3 * m)

    def restricted(self, g) -> np.ndarray:
        """R g (a (num_dofs,) vec3 device array) down to the coarsest level, flat (float64)."""
        d, x = self.op.device, g
        for level in self.levels[:-1]:
            nxt = wp.zeros(level.r.nrow, dtype=wp.vec3, device=d)
            wp.launch(mgk.bsr_product, dim=level.r.nrow,
                      inputs=[level.r.offsets, level.r.columns, level.r.values, x, nxt, 0], device=d)
            x = nxt
        return x.numpy().astype(np.float64).reshape(-1)

    # -- the cycle ----------------------------------------------------------------------------
    def _coarse_solve_op(self, level: _Level):
        d = self.op.device
        if d.is_cpu:  # zero-copy views; einsum's loop, not BLAS, whose spinning threads would take the second core
            inverse, rc, ec = self.inverse.numpy(), level.b.numpy().reshape(-1), level.x.numpy().reshape(-1)
            return lambda: np.einsum("ij,j->i", inverse, rc, out=ec)
        return wp.launch(mgk.dense_solve, dim=level.size, inputs=[self.inverse, level.b, level.x], device=d,
                         record_cmd=True).launch

    def cycle_ops(self, r, z, started: bool = False) -> list:
        """z = V r: the recorded launches of one V-cycle from the fine residual r.
        ``sweeps`` Jacobi sweeps down (the first from zero: D^-1 b) and as many up, so
        the cycle is symmetric; each level ping-pongs between its ``x`` and ``y``.
        started: the finest level's first sweep D^-1 r is already in its ``x`` (CG's
        update writes it, ``iteration_ops``)."""
        op, levels = self.op, self.levels
        ops = []

        def launch(kernel, row_offsets, args):
            ops.append(self._row_kernel(kernel, row_offsets, args, True))

        def uniform(size):
            return size  # rows of one block's cost each

        def bsr(m):
            return [m.offsets, m.columns, m.values]

        bs = [r] + [lv.b for lv in levels[1:]]
        current, spare = [lv.x for lv in levels], [lv.y for lv in levels]
        for k, level in enumerate(levels[:-1]):
            b, x, y = bs[k], current[k], spare[k]
            if not (started and k == 0):
                launch(mgk.jacobi_start, uniform(level.size), [level.dinv, b, x])
            for _ in range(self.sweeps - 1):
                launch(mgk.jacobi_sweep, level.a.row_offsets, bsr(level.a) + [level.dinv, b, x, y])
                x, y = y, x
            launch(mgk.bsr_residual, level.a.row_offsets, bsr(level.a) + [x, b, y])
            launch(tk.weighted_product, level.r_offsets,
                   [level.r.offsets, level.r.columns, level.r_weights, y, bs[k + 1]])
            current[k], spare[k] = x, y
        ops.append(self._coarse_solve_op(levels[-1]))
        for k in range(len(levels) - 2, -1, -1):
            level, b, x, y = levels[k], bs[k], current[k], spare[k]
            launch(tk.weighted_product_add, level.p_offsets,
                   [level.p.offsets, level.p.columns, level.p_weights, current[k + 1], x])
            for sweep in range(self.sweeps):
                out = z if (k == 0 and sweep == self.sweeps - 1) else y
                launch(mgk.jacobi_sweep, level.a.row_offsets, bsr(level.a) + [level.dinv, b, x, out])
                x, y = out, x
            current[k] = x
        return ops

    def _ops(self, r, z, started: bool = False) -> list:
        """The cycle z = V r as recorded launches, kept while the levels' matrices are
        those they were recorded on (``_version``, bumped by every rebuild): a solve
        needs it twice (its first direction and its iterations), and recording the
        cycle's launches took 1.4-1.6 ms each time (implant_inflate), more than a
        tenth of a CG iteration."""
        cached = self._cycle.get(started)
        if cached is not None:
            (r0, z0, version, pool), ops = cached
            if r0 is r and z0 is z and version == self._version and pool is self.op.pool:
                return ops
        if len(self.levels) == 1:  # nothing coarser: the dense solve is the whole cycle
            only = self.levels[0]
            ops = [lambda: wp.copy(only.b, r), self._coarse_solve_op(only), lambda: wp.copy(z, only.x)]
        else:
            ops = self.cycle_ops(r, z, started)
        self._cycle[started] = ((r, z, self._version, self.op.pool), ops)
        return ops

    def apply(self, r, z):
        """z = V r, now (tests, and the Newton fallback's checks)."""
        for step in self._ops(r, z):
            step()

    def start(self, ws):
        """z = V r for the first direction, and sc[RZ_NEW] = r.z (``PCG.solve``)."""
        d, n = self.op.device, self.op.num_dofs
        self.apply(ws.r, ws.z)
        wp.launch(mgk.clear_rz, dim=1, inputs=[ws.sc], device=d)
        wp.launch(mgk.rz_dot, dim=n, inputs=[ws.r, ws.z, ws.sc], device=d)

    def iteration_ops(self, ws, dv) -> list:
        """The recorded update and direction of one CG iteration with z = V r."""
        op, n = self.op, self.op.num_dofs
        if len(self.levels) > 1:  # the cycle's first sweep fused into the update: one pass less
            fine = self.levels[0]
            update = [op.op(mgk.cg_update_residual_smooth, n, [ws.p, ws.ap, ws.sc, dv, ws.r, fine.dinv, fine.x],
                            True)]
            cycle = self._ops(ws.r, ws.z, started=True)
        else:
            update = [op.op(mgk.cg_update_residual, n, [ws.p, ws.ap, ws.sc, dv, ws.r], True)]
            cycle = self._ops(ws.r, ws.z)
        return (update + cycle
                + [op.op(mgk.rz_dot, n, [ws.r, ws.z, ws.sc], True),
                   op.op(cgk.cg_direction, n, [ws.z, ws.sc, ws.p], True)])
