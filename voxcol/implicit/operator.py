"""The implicit system's matrix, matrix-free: y = cm M p + ck K p + cc C p.

Every force term (``voxcol.terms``) keeps its Jacobian as a few numbers per element,
filled by its ``assemble`` at the state of the step; the product replays the terms'
launches. The operator assembles ELEMENT terms (springs, cells), then the SLOTS
terms' rows of one shared contact slot table (collisions, walls: up to four vertices
with weights and a normal each, multiplied by one kernel), then RANK_ONE terms (a
fill pressure), each group in the order of the simulator's terms.

Threads (CPU): the springs are split into contiguous ranges balanced by cost, each
thread t > 0 writing its springs' part into a private buffer, which are added in
thread order (Warp's CPU atomics are plain read-modify-writes, not safe across
concurrent launches); thread 0 takes the mass, its springs, the cells, the slots and
the rank-one terms. Results are bit-identical for a given thread count.
"""

from __future__ import annotations

import warp as wp

from ..kernels import cg as cgk
from ..kernels import implicit as ik
from ..parallel import CELL_COST_IN_SPRINGS, WorkerPool, spring_cuts
from ..terms import JacobianKind


class Operator:
    """cm M + ck K + cc C of a model's terms (K = -df/dx, C = -df/dv, both clamped
    positive semi-definite when ``psd``), with its block diagonal.

    model: the ``voxcol.model.Model``; terms: the simulator's ``ForceTerm`` list;
    threads: CPU threads of the product (1 on CUDA); psd: clamp the indefinite parts.
    State arrays are the model's (``x``, ``v``, ``mass``, ``inv_mass``); ``mask`` is 1
    on free vertices, 0 on fixed and driven ones; ``pdiag``/``pinv`` the 3x3 block
    diagonal and its inverse; ``coarse_level`` a ``TwoLevel`` or None.
    """

    def __init__(self, model, terms, *, threads: int, psd: bool):
        self.model = model
        self.device = d = model.device
        self.num_dofs = n = model.num_vertices
        self.psd = bool(psd)
        self.threads = threads
        self.x, self.v, self.mass, self.inv_mass = model.positions, model.velocities, model.masses, model.inv_masses
        order = (JacobianKind.ELEMENT, JacobianKind.SLOTS, JacobianKind.RANK_ONE)
        self.terms = [t for kind in order for t in terms if t.jacobian_kind == kind]
        self.element_terms = [t for t in self.terms if t.jacobian_kind == JacobianKind.ELEMENT]
        self.slot_terms = [t for t in self.terms if t.jacobian_kind == JacobianKind.SLOTS]
        self.rank_one_terms = [t for t in self.terms if t.jacobian_kind == JacobianKind.RANK_ONE]
        self.mask = wp.zeros(n, dtype=float, device=d)
        self.pdiag = wp.zeros(n, dtype=wp.mat33, device=d)
        self.pinv = wp.zeros(n, dtype=wp.mat33, device=d)
        self.no_forces = wp.zeros(n, dtype=wp.vec3, device=d)  # sink for spring forces not wanted
        ns, nc = model.num_springs, model.num_cells
        sj = ik.SpringJac()
        sj.n = wp.zeros(ns, dtype=wp.vec3, device=d)
        sj.ks = wp.zeros(ns, dtype=float, device=d)
        sj.kg = wp.zeros(ns, dtype=float, device=d)
        sj.c = model.springs.damping
        self.spring_jac = sj
        self.cell_grad = wp.zeros((nc, 8), dtype=wp.vec3, device=d)
        self.cell_kv = wp.zeros(nc, dtype=float, device=d)
        self.cell_kp = wp.zeros(nc, dtype=float, device=d)
        self._split_springs()
        self.contact_jac = None
        self.num_slots = 0
        self._slot_layout = None
        self.coarse_level = None
        self.pool: WorkerPool | None = None
        # The surface contact rule's stiffness: its exact, PSD-projected Hessian where
        # set (the quasi-static load step sets it), else the fixed-normal J^T n n^T J.
        self.exact_contact_hessian = False

    def _split_springs(self):
        """Per thread: its range of springs (array views, no copies); a private product
        buffer per thread t > 0. Thread 0 also takes the mass, cells and contacts."""
        cuts = spring_cuts(self.model.num_springs, self.threads, CELL_COST_IN_SPRINGS * self.model.num_cells)
        sd, sj = self.model.springs, self.spring_jac
        self.spring_ranges = [(sd.pairs[a:b], sj.n[a:b], sj.ks[a:b], sj.kg[a:b], sj.c[a:b])
                              for a, b in zip(cuts[:-1], cuts[1:])]
        self.partials = [wp.zeros(self.num_dofs, dtype=wp.vec3, device=self.device) for _ in range(self.threads - 1)]

    def _ensure_slots(self) -> list[tuple]:
        """(term, slots) of every SLOTS term; the slot table resized when they change."""
        slots = [(t, t.slot_count()) for t in self.slot_terms]
        layout = tuple((id(t), s) for t, s in slots)
        if layout != self._slot_layout:
            total = max(sum(s for _, s in slots), 1)
            d = self.device
            cj = ik.ContactJac()
            cj.idx = wp.full(total, wp.vec4i(-1, -1, -1, -1), dtype=wp.vec4i, device=d)
            cj.w = wp.zeros(total, dtype=wp.vec3, device=d)
            cj.n = wp.zeros(total, dtype=wp.vec3, device=d)
            for key in ("kn", "kt", "cn", "cf"):
                setattr(cj, key, wp.zeros(total, dtype=float, device=d))
            cj.full = wp.zeros(total, dtype=wp.int32, device=d)
            cj.hess = wp.zeros((total, 10), dtype=wp.mat33, device=d)
            self.contact_jac = cj
            self.num_slots = total
            self._slot_layout = layout
        return slots

    # -- assembly --------------------------------------------------------------------
    def update_mask(self):
        """The free-vertex mask from the model's inverse masses."""
        wp.launch(ik.set_mask, dim=self.num_dofs, inputs=[self.inv_mass, self.mask], device=self.device)

    def assemble(self, cm: float, ck: float, cc: float, forces=None):
        """Every term's Jacobian data at the current state, the block diagonal of
        cm M + ck K + cc C inverted into ``pinv``, and the coarse level brought up to
        date; ``forces``: an array the springs also add their forces into."""
        d = self.device
        wp.launch(ik.init_diagonal, dim=self.num_dofs, inputs=[self.mass, cm, self.pdiag], device=d)
        slots = dict((id(t), s) for t, s in self._ensure_slots())
        self.contact_jac.full.zero_()  # a slot is full only where its term writes it so now
        base = 0
        for term in self.terms:
            if term.jacobian_kind == JacobianKind.SLOTS:
                count = slots[id(term)]
                if count:
                    term.assemble(self, base, cm, ck, cc)
                base += count
            else:
                term.assemble(self, 0, cm, ck, cc, forces=forces)
        wp.launch(ik.invert_diagonal, dim=self.num_dofs, inputs=[self.pdiag, self.mask, self.pinv], device=d)
        if self.coarse_level is not None:
            self.coarse_level.update(cm, ck, cc)

    # -- the product, as lists of launches ---------------------------------------------
    def op(self, kernel, dim: int, inputs: list, record: bool):
        """A launch now (returns None) or recorded (returns its replay: 2-4 us instead
        of the 15-20 us of packing the arguments of a CG kernel again)."""
        if not record:
            wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)
            return None
        return wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, record_cmd=True).launch

    @staticmethod
    def now_or_later(fn, record: bool):
        """``fn`` itself when recording (run it with the replays), else run it now."""
        if record:
            return fn
        fn()
        return None

    def _thread_ops(self, t: int, p, y, cm, ck, cc, record: bool) -> list:
        """Thread t's part of y = A p: thread 0 the mass and every term's part into y;
        thread t > 0 its springs into its private buffer."""
        ops = []
        if t:
            y = self.partials[t - 1]
            ops.append(self.now_or_later(y.zero_, record))
        else:
            ops.append(self.op(ik.mass_product, self.num_dofs, [self.mass, p, cm, y], record))
        for term in self.element_terms:
            ops += term.product_ops(self, t, p, y, ck, cc, record)
        if not t and self.num_slots:  # one kernel over every SLOTS term's rows
            ops.append(self.op(ik.contact_product, self.num_slots, [self.contact_jac, p, ck, cc, y], record))
        for term in self.rank_one_terms:
            ops += term.product_ops(self, t, p, y, ck, cc, record)
        return [op for op in ops if op is not None]

    def product_ops(self, p, y, cm, ck, cc, record: bool, filter_dot=None) -> list:
        """The product y = cm M p + ck K p + cc C p (unfiltered): run now when not
        ``record``, else returned as replays. Threads run their parts at once, then
        the private buffers are added in thread order. filter_dot: (q, sc), recording
        only: then y = S y and q.y into sc[PAP] as well (CG's ``filter_dot``, fused
        into the last buffer's addition where there are threads)."""
        if self.threads == 1:
            ops = self._thread_ops(0, p, y, cm, ck, cc, record)
            if filter_dot is not None:
                ops.append(self.op(cgk.filter_dot, self.num_dofs, [y, filter_dot[0], self.mask, filter_dot[1]], True))
            return ops
        pool = self.worker_pool()
        if not record:
            pool.run([lambda t=t: self._thread_ops(t, p, y, cm, ck, cc, False) for t in range(self.threads)])
            for partial in self.partials:
                self.op(cgk.add_vectors, self.num_dofs, [y, partial], False)
            return []
        parts = [self._thread_ops(t, p, y, cm, ck, cc, True) for t in range(self.threads)]
        jobs = [lambda ops=ops: [op() for op in ops] for ops in parts]
        adds = [self.op(cgk.add_vectors, self.num_dofs, [y, partial], True) for partial in self.partials]
        if filter_dot is not None:  # one pass less an iteration
            q, sc = filter_dot
            adds[-1] = self.op(cgk.add_filter_dot, self.num_dofs, [y, self.partials[-1], q, self.mask, sc], True)
        return [lambda: pool.run(jobs)] + adds

    def worker_pool(self) -> WorkerPool:
        """The CPU threads (``threads``) the product and the multigrid's row kernels are
        split over: started at first use, and again after ``close()``."""
        if self.pool is None:
            self.pool = WorkerPool(self.threads, name="voxcol-implicit")
        return self.pool

    def product(self, p: wp.array, y: wp.array, cm: float, ck: float, cc: float):
        """y = cm M p + ck K p + cc C p (unfiltered), from the assembled data."""
        self.product_ops(p, y, cm, ck, cc, record=False)

    def close(self):
        if self.pool is not None:
            self.pool.close()
            self.pool = None

