"""Linearly implicit backward Euler: large stable time steps (Baraff & Witkin 1998).

One Newton step of backward Euler per time step h. With f0 the force at the start
of the step (springs, contacts, walls, fill pressure, gravity, global damping),
K = -df/dx and C = -df/dv (both positive semi-definite, see below):

    (M (1 + h beta) + h C + h^2 K) dv = h (f0 - beta M v0) - h^2 K v0,
    v1 = v0 + dv,   x1 = x0 + h v1,

solved matrix-free by conjugate gradients with a two-level preconditioner, block
Jacobi plus a coarse solve over aggregates' translations (kernels in
``voxcol.kernels.implicit`` and ``voxcol.kernels.coarse``). What goes into K and C:

* springs of every law: K = k_t n n^T + (T/L)(I - n n^T), k_t = dT/dL of the law;
  T/L is clamped at 0 in compression (the geometric term of a compressed spring is
  negative and would make the matrix indefinite); C = c n n^T (Kelvin-Voigt);
* penalty contacts read from each Collision's detector after its ``apply()``:
  "line" k n n^T (its transverse k (r - d)/d term is negative and dropped),
  "normal" k*taper n n^T at A's vertex normal, "plane3" k*taper J^T n n^T J over the
  same three A vertices and barycentric weights as the force kernel; damping
  c n n^T on approach, regularised friction as a transverse damper
  mu f_n / sqrt(v_t^2 + v_s^2); normals, weights and tapers are held fixed over the
  step;
* plane walls: k n n^T behind the plane, c n n^T on approach;
* cell volume terms (bodies whose materials have poisson_ratio > 1/4 carry
  ``body.cells``; their forces come from the simulator's ``CellVolumeTerm`` force
  term, computed at the start of the step like every other force): the PSD part
  (K/V0) g g^T of the Hessian of U = K V0 (V/V0 - 1)^2 / 2, g = dV/dx over the 8
  corners at the start of the step. The other part of the Hessian,
  K (V/V0 - 1) d2V/dx2 (dU/dx = K (V/V0 - 1) g), is indefinite and dropped when
  ``psd`` (it vanishes at V = V0 and is of relative size |V/V0 - 1|);
  ``psd=False`` keeps it;
* an expander's fill pressure p = K (V_t - V) / V_t on the cavity, f = p g with
  g = dV/dx: (K / V_t) g g^T while the fluid pushes, a dense rank-one block applied
  as g (g . p) (its pressure-times-dg/dx part is dropped). It must be implicit: the
  cavity's collective mode has omega^2 = (K / V_t) |g|^2 / m, some 10^4 rad/s for
  implant_inflate, far above 1/h;
* global damping beta implicitly (M beta on the diagonal).

Fixed and driven vertices are filtered: dv = 0 for a fixed vertex, and for a driven
one the velocity change that lands it on its path at the end of the step; their
coupling to the free vertices moves to the right-hand side, and CG works on the free
degrees of freedom only. Drivers still place their vertices exactly after the step.

The contact set is the one found at the start of the step (as in the explicit
path); a contact that starts inside a step is felt from the next one.
"""

from __future__ import annotations

import logging
import math
import time as _time
from typing import Sequence

import numpy as np
import warp as wp

from . import _checks
from .body import Body
from .kernels import implicit as ik
from .kernels import springs as spring_kernels
from .simulator import Simulator

log = logging.getLogger("voxcol.implicit")

SOLVERS = ("pcg", "warp")
MAX_BACKTRACKS = 4  # quasi-static: halvings of a step whose net force grew ...
BACKTRACK_GROWTH = 2.0  # ... by more than this factor (Newton on contacts is not monotone)
CELL_COST_IN_SPRINGS = 4  # measured: 0.49 ms for 19 200 cells, 1.6 ms for 267 380 springs


class ImplicitSimulator(Simulator):
    """Simulator with the linearly implicit backward-Euler step.

    Same arguments as ``Simulator`` (the explicit stability check is skipped: the
    point is a dt above it; ``stability_limit()`` still reports the explicit bound),
    plus:

    tolerance: relative residual |r| / |b| at which CG stops (b the filtered
        right-hand side); max_iterations: CG iteration cap per step;
    atol: absolute floor on |r| [N*s] (a momentum): a body at rest has a right-hand
        side near float32's underflow, where no relative residual can be reached;
    check_every: iterations between host reads of the residual (default 1 on the
        CPU, where a read costs nothing, 8 on CUDA);
    psd: clamp the indefinite parts of the Jacobian (compressed springs' and line
        contacts' geometric terms, the cell volume terms' K (V/V0 - 1) d2V/dx2) so
        the matrix is SPD (False: the exact Jacobian, for tests; CG may then fail);
    warm_start: start CG from the previous step's dv;
    solver: "pcg" (the kernels here: on-device scalars, recorded launches) or "warp"
        (``warp.optim.linear.cg`` with a LinearOperator, the same operator and
        preconditioner);
    threads: CPU threads for the CG product (None or 0: all cores; 1 on CUDA).
        Results are bit-identical for a given thread count;
    coarse: edge of the aggregates of the two-level preconditioner, in lattice
        spacings of each body (0: block Jacobi alone). Each aggregate's rigid
        translation is a coarse unknown; the coarse matrix P^T A P is assembled and
        inverted (dense) and its correction added to block Jacobi (additive
        two-level), so the smooth modes, which block Jacobi resolves slowly, are
        solved directly. The edge grows by half until there are at most
        ``max_coarse_unknowns`` (3 per aggregate);
    coarse_refresh: ``step()`` calls (frames, in the runner) between rebuilds of the
        coarse matrix (its inverse is the costly part; a stale one is still a valid
        preconditioner).

    After each step: ``last_iterations``, ``last_residual`` (relative), ``converged``
    (of the last step); per ``step()`` call (a frame in the runner):
    ``max_iterations_in_frame``, ``iterations_in_frame``, ``max_residual_in_frame``,
    ``failures_in_frame``, ``converged_in_frame``; over the run: ``total_iterations``,
    ``total_failures``. A step whose CG did not converge is still taken (with the
    iterate reached) and logged once per ``step()`` call as a warning.
    """

    def __init__(
        self,
        bodies: Sequence[Body],
        collisions: Sequence = (),
        drivers: Sequence = (),
        force_terms: Sequence = (),
        *,
        dt: float,
        gravity=(0.0, 0.0, -9.81),
        damping: float = 0.0,
        tolerance: float = 1.0e-3,
        max_iterations: int = 200,
        atol: float = 1.0e-15,
        check_every: int | None = None,
        psd: bool = True,
        warm_start: bool = True,
        solver: str = "pcg",
        threads: int | None = None,
        coarse: float = 4.0,
        coarse_refresh: int = 8,
        max_coarse_unknowns: int = 1500,
    ):
        # Threads: only the CG product is split, the springs into contiguous ranges
        # with a private result buffer per thread, summed in thread order (Warp's CPU
        # atomics are plain read-modify-writes, not safe across concurrent launches);
        # the product is about 90 % of a step. Everything else (assembly, the CG
        # vector updates) is one launch per kernel on the calling thread.
        super().__init__(bodies, collisions, drivers, force_terms, dt=dt, gravity=gravity, damping=damping,
                         check_stability=False, threads=threads)
        self.tolerance = _checks.positive("tolerance", tolerance)
        self.atol = _checks.non_negative("atol", atol)
        self.max_iterations = _checks.positive_int("max_iterations", max_iterations)
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        self.psd = bool(psd)
        self.coarse = _checks.non_negative("coarse", coarse)
        self._aggregate = None
        self.coarse_refresh = _checks.positive_int("coarse_refresh", coarse_refresh)
        self.max_coarse_unknowns = _checks.positive_int("max_coarse_unknowns", max_coarse_unknowns)
        self._coarse_stale = True  # rebuild the coarse matrix at the next assembly
        self._coarse_key = None  # the (cm, ck, cc) it was built for
        self._frames_since_coarse = 0
        self.warm_start = bool(warm_start)
        model = self.model
        d = self.device = model.device
        if check_every is None:
            check_every = 1 if d.is_cpu else 8
        self.check_every = _checks.positive_int("check_every", check_every)

        # The model's arrays are the unknowns' state: no gather or scatter.
        n = self.num_dofs = model.num_vertices
        self.num_springs_total = model.num_springs
        self.num_cells_total = model.num_cells
        self._build_jacobian_data()
        f3 = lambda: wp.zeros(n, dtype=wp.vec3, device=d)  # noqa: E731
        self.x, self.v, self.f = model.positions, model.velocities, model.forces
        self.b, self.dv, self.dv_prev = f3(), f3(), f3()
        self.r, self.z, self.p, self.ap = f3(), f3(), f3(), f3()
        self.mass = model.masses
        self.inv_mass = model.inv_masses
        self.mask = wp.zeros(n, dtype=float, device=d)
        self.pdiag = wp.zeros(n, dtype=wp.mat33, device=d)
        self.pinv = wp.zeros(n, dtype=wp.mat33, device=d)
        self.sc = wp.zeros(8, dtype=float, device=d)
        self.count = wp.zeros(1, dtype=wp.int32, device=d)
        self.hist = wp.zeros(self.max_iterations + 1, dtype=float, device=d)
        self._norms = wp.zeros(2, dtype=float, device=d)
        self._no_forces = wp.zeros(n, dtype=wp.vec3, device=d)  # sink for spring forces not wanted
        self._fills = [t for t in self.force_terms if hasattr(t, "bulk_modulus") and hasattr(t, "triangles")]
        self._fill_grad = [wp.zeros(n, dtype=wp.vec3, device=d) for _ in self._fills]  # g of each fill, global
        self._fill_coefficient = [wp.zeros(1, dtype=float, device=d) for _ in self._fills]
        self._fill_dot = [wp.zeros(1, dtype=float, device=d) for _ in self._fills]
        self._build_spring_ranges()
        self._slots = None
        self._slot_layout = None
        self._warp_cg = None

        self.last_iterations = 0
        self.last_residual = 0.0
        self.converged = True
        self.total_iterations = 0
        self.total_failures = 0
        self.steps_done = 0
        self._reset_frame()

    # -- set-up ------------------------------------------------------------------------
    def _build_jacobian_data(self):
        """Per-spring and per-cell Jacobian data, filled by ``assemble``."""
        d, ns, nc = self.device, self.num_springs_total, self.num_cells_total
        sj = ik.SpringJac()
        sj.n = wp.zeros(ns, dtype=wp.vec3, device=d)
        sj.ks = wp.zeros(ns, dtype=float, device=d)
        sj.kg = wp.zeros(ns, dtype=float, device=d)
        sj.c = self.model.springs.damping
        self.spring_jac = sj
        self.cell_grad = wp.zeros((nc, 8), dtype=wp.vec3, device=d)
        self.cell_kv = wp.zeros(nc, dtype=float, device=d)
        self.cell_kp = wp.zeros(nc, dtype=float, device=d)

    def _build_spring_ranges(self):
        """Per thread t > 0: its range of springs (array views, no copies) and a private
        product buffer; thread 0 takes the first range, the mass, cells and contacts."""
        ns, T = self.num_springs_total, self.threads
        # Balance by cost: a cell's product (8 corners) costs about 4 springs'.
        share = (ns + CELL_COST_IN_SPRINGS * self.num_cells_total) / T
        first = min(ns, max(0, round(share - CELL_COST_IN_SPRINGS * self.num_cells_total)))
        cuts = [0] + [first + round((ns - first) * t / max(1, T - 1)) for t in range(T)] if T > 1 else [0, ns]
        sd, sj = self.model.springs, self.spring_jac
        self._spring_ranges = [(sd.pairs[a:b], sj.n[a:b], sj.ks[a:b], sj.kg[a:b], sj.c[a:b])
                               for a, b in zip(cuts[:-1], cuts[1:])]
        self._partials = [wp.zeros(self.num_dofs, dtype=wp.vec3, device=self.device) for _ in range(T - 1)]

    def _contact_terms(self):
        """(kind, term, slots) of every contact-like term, in a fixed order."""
        out = []
        for col in self.collisions:
            name = col.eliminator.name
            det = col.detector
            out.append((name, col, det.capacity if name == "line" else det.num_b))
        for term in self.force_terms:
            if hasattr(term, "point") and hasattr(term, "normal") and hasattr(term, "indices"):
                out.append(("wall", term, int(term.indices.shape[0])))
        return out

    def _ensure_slots(self):
        terms = self._contact_terms()
        layout = tuple((k, id(t), s) for k, t, s in terms)
        if layout != self._slot_layout:
            total = max(sum(s for _, _, s in terms), 1)
            d = self.device
            cj = ik.ContactJac()
            cj.idx = wp.full(total, wp.vec4i(-1, -1, -1, -1), dtype=wp.vec4i, device=d)
            cj.w = wp.zeros(total, dtype=wp.vec3, device=d)
            cj.n = wp.zeros(total, dtype=wp.vec3, device=d)
            for key in ("kn", "kt", "cn", "cf"):
                setattr(cj, key, wp.zeros(total, dtype=float, device=d))
            self.contact_jac = cj
            self.num_slots = total
            self._slot_layout = layout
        return terms

    # -- forces ----------------------------------------------------------------------------
    def compute_forces(self, with_springs: bool = True):
        """Forces [N] at the current state into every body's ``forces`` (springs,
        contacts, walls, fill pressure; no gravity, no global damping), as the
        explicit step computes them. The step itself passes with_springs=False: its
        spring pass (``assemble``) adds the spring forces into the global ``f``."""
        for body in self.bodies:
            wp.copy(body.forces, body.external_forces)
            if body.num_springs and with_springs:
                wp.launch(spring_kernels.accumulate_spring_forces, dim=body.num_springs,
                          inputs=[body.springs, body.positions, body.velocities], outputs=[body.forces],
                          device=body.device)
        for col in self.collisions:
            col.apply()
        for term in self.force_terms:
            if hasattr(term, "mean_force"):  # a wall: its force always, its metric at the end of a step
                term.apply_forces(measure=False)
            elif not getattr(term, "after_step", False):
                term.apply_forces()

    def _sample_end_of_step(self):
        """Contacts at the end state, then the force terms that measure them
        (``after_step``) and the walls' metrics: the force backward Euler applied over
        the step is the end-of-step force, so a frame's mean of these is the applied
        mean, and (when anything is measured) the collisions' contacts and contact
        forces read after a frame are those of its end state. One more detection per
        step, a small part of a CG solve; ``body.forces`` is not used after it."""
        sampled = [term for term in self.force_terms if getattr(term, "after_step", False)]
        walls = [term for term in self.force_terms if hasattr(term, "mean_force")]
        if not sampled and not walls:
            return
        for col in self.collisions:
            col.apply()
        for term in sampled:
            term.apply_forces()
        for wall in walls:
            wall.apply_forces(measure=True)

    def _gather(self):
        """The free-vertex mask from the model's inverse masses (fixed and driven
        vertices have 0)."""
        wp.launch(ik.set_mask, dim=self.num_dofs, inputs=[self.inv_mass, self.mask], device=self.device)

    # -- the Jacobian -------------------------------------------------------------------
    def assemble(self, cm: float, ck: float, cc: float, spring_forces: bool = True):
        """Jacobian data at the current (gathered) state, and the block diagonal of
        cm M + ck K + cc C inverted into the preconditioner; with ``spring_forces``
        the spring forces are added into the global ``f`` in the same pass."""
        d = self.device
        wp.launch(ik.init_diagonal, dim=self.num_dofs, inputs=[self.mass, cm, self.pdiag], device=d)
        if self.num_springs_total:
            sd, sj = self.model.springs, self.spring_jac
            wp.launch(ik.spring_jacobians, dim=self.num_springs_total, device=d,
                      inputs=[sd.pairs, sd.rest_length, sd.stiffness, sd.damping, sd.law, sd.law_params, self.x,
                              self.v, 1 if self.psd else 0, ck, cc, sj.n, sj.ks, sj.kg, self.pdiag,
                              self.f if spring_forces else self._no_forces])
        if self.num_cells_total:
            wp.launch(ik.cell_jacobians, dim=self.num_cells_total, device=d,
                      inputs=[self.model.cells.corners, self.model.cells.rest_volume, self.model.cells.modulus, self.x,
                              1 if self.psd else 0, ck, self.cell_grad, self.cell_kv, self.cell_kp, self.pdiag])
        terms = self._ensure_slots()
        base = 0
        cj = self.contact_jac
        for kind, term, slots in terms:
            if slots == 0:
                continue
            if kind == "wall":
                b = term.body
                wp.launch(ik.wall_jacobians, dim=slots, device=d,
                          inputs=[term.indices, b.positions, b.velocities, wp.vec3(*term.point),
                                  wp.vec3(*term.normal), float(term.stiffness), float(term.damping),
                                  b.offset, base, ck, cc, cj, self.pdiag])
            else:
                col = term
                a, bb, det, el = col.body_a, col.body_b, col.detector, col.eliminator
                oa, ob = a.offset, bb.offset
                if kind == "line":
                    wp.launch(ik.line_contact_jacobians, dim=slots, device=d,
                              inputs=[det.contacts, a.positions, a.velocities, bb.positions, bb.velocities,
                                      el.params, oa, ob, base, 1 if self.psd else 0, ck, cc, cj, self.pdiag])
                elif kind == "normal":
                    normals = el.outward_normals(a)
                    wp.launch(ik.normal_contact_jacobians, dim=slots, device=d,
                              inputs=[det.contacts, a.positions, a.velocities, normals, bb.positions,
                                      bb.velocities, det.vertices_b, el.params, oa, ob, base, ck, cc, cj,
                                      self.pdiag])
                elif kind == "plane3":
                    normals = el.outward_normals(a)
                    data = det.data
                    wp.launch(ik.plane3_contact_jacobians, dim=slots, device=d,
                              inputs=[data.grid, data.bounds, data.sorted, det.contacts, a.positions,
                                      a.velocities, normals, bb.positions, bb.velocities, det.vertices_b,
                                      el.params, oa, ob, base, ck, cc, cj, self.pdiag])
                else:
                    raise ValueError(f"no implicit Jacobian for eliminator {kind!r}")
            base += slots
        for fill, grad, coefficient in zip(self._fills, self._fill_grad, self._fill_coefficient):
            o, b = fill.body.offset, fill.body
            grad.zero_()
            wp.launch(ik.volume_gradient, dim=fill.triangles.shape[0], inputs=[b.positions, fill.triangles, o, grad],
                      device=d)
            wp.launch(ik.pressure_stiffness, dim=1, device=d,
                      inputs=[fill._volume, fill.schedule.volume(fill._time), fill.bulk_modulus, coefficient])
            wp.launch(ik.pressure_diagonal, dim=b.num_vertices, inputs=[grad, coefficient, ck, o, self.pdiag],
                      device=d)
        wp.launch(ik.invert_diagonal, dim=self.num_dofs, inputs=[self.pdiag, self.mask, self.pinv], device=d)
        if self.coarse:
            if self._aggregate is None or not np.array_equal(self.mask.numpy() > 0, self._aggregate_mask):
                self._build_aggregates()  # a vertex was freed or constrained: new aggregates
                self._coarse_stale = True
            if self._coarse_stale or self._coarse_key != (cm, ck, cc):
                self._assemble_coarse(cm, ck, cc)
                self._coarse_stale, self._coarse_key = False, (cm, ck, cc)

    # -- the coarse level ----------------------------------------------------------------
    def _build_aggregates(self):
        """Blocks of ``coarse`` x ``coarse`` x ``coarse`` lattice spacings of each body's
        rest shape; constrained vertices (mask 0) belong to none."""
        free = self.mask.numpy() > 0
        edge = float(self.coarse)
        while True:
            aggregate = np.full(self.num_dofs, -1, np.int64)
            count = 0
            for b in self.bodies:
                o, n = b.offset, b.num_vertices
                xr = b.rest_positions.numpy().astype(np.float64)
                key = np.floor((xr - xr.min(axis=0)) / (edge * float(b.spacing)) + 1e-9).astype(np.int64)
                ids = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
                f = free[o:o + n]
                used, ids_free = np.unique(ids[f], return_inverse=True)
                aggregate[o:o + n][f] = count + ids_free
                count += len(used)
            if 3 * count <= self.max_coarse_unknowns:
                break
            edge *= 1.5
        self.num_aggregates = count
        self.aggregate_edge = edge  # in lattice spacings
        d = self.device
        self._aggregate = wp.array(aggregate.astype(np.int32), dtype=wp.int32, device=d)
        self._aggregate_mask = free.copy()
        m = 3 * max(count, 1)
        self._coarse_matrix = wp.zeros((m, m), dtype=float, device=d)
        self._coarse_inverse = wp.zeros((m, m), dtype=float, device=d)
        self._rc = wp.zeros(m, dtype=float, device=d)
        self._ec = wp.zeros(m, dtype=float, device=d)

    def _assemble_coarse(self, cm, ck, cc):
        """P^T A P from the assembled Jacobian data, inverted on the host."""
        from .kernels import coarse as ck_kernels

        d, agg, ac = self.device, self._aggregate, self._coarse_matrix
        ac.zero_()
        wp.launch(ck_kernels.coarse_mass, dim=self.num_dofs, inputs=[self.mass, agg, cm, ac], device=d)
        if self.num_springs_total:
            sd, sj = self.model.springs, self.spring_jac
            wp.launch(ck_kernels.coarse_springs, dim=self.num_springs_total, device=d,
                      inputs=[sd.pairs, sj.n, sj.ks, sj.kg, sj.c, agg, ck, cc, ac])
        if self.num_cells_total:
            wp.launch(ck_kernels.coarse_cells, dim=self.num_cells_total, device=d,
                      inputs=[self.model.cells.corners, self.cell_grad, self.cell_kv, agg, ck, ac])
        if self.num_slots:
            wp.launch(ck_kernels.coarse_contacts, dim=self.num_slots, inputs=[self.contact_jac, agg, ck, cc, ac],
                      device=d)
        if not self.num_aggregates:  # nothing free: every aggregate index is -1 and the correction adds nothing
            self._coarse_inverse.zero_()
            return
        a = ac.numpy().astype(np.float64)
        for grad, coefficient in zip(self._fill_grad, self._fill_coefficient):  # k (P^T g)(P^T g)^T of each fill
            self._rc.zero_()
            wp.launch(ck_kernels.restrict, dim=self.num_dofs, inputs=[grad, agg, self._rc], device=d)
            gc = self._rc.numpy().astype(np.float64)
            a += (ck * float(coefficient.numpy()[0])) * np.outer(gc, gc)
        self._coarse_inverse.assign(np.linalg.inv(0.5 * (a + a.T)).astype(np.float32))

    def _coarse_solve_op(self):
        """ec = A_c^-1 rc, as a callable."""
        from .kernels import coarse as ck_kernels

        d, rc, ec = self.device, self._rc, self._ec
        if d.is_cpu:  # zero-copy views; einsum's loop, not BLAS, whose spinning threads would take the second core
            inverse, rc_np, ec_np = self._coarse_inverse.numpy(), rc.numpy(), ec.numpy()
            return lambda: np.einsum("ij,j->i", inverse, rc_np, out=ec_np)
        return lambda: wp.launch(ck_kernels.coarse_solve, dim=rc.shape[0], inputs=[self._coarse_inverse, rc, ec],
                                 device=d)

    def _coarse_correct(self, r, z, scale: float = 1.0, sc=None):
        """z += scale P A_c^-1 P^T r, and its part of r.z into the CG scalars ``sc``
        (default the solver's). The CG loop runs the same steps fused into its update
        and direction kernels."""
        from .kernels import coarse as ck_kernels

        agg, rc, ec = self._aggregate, self._rc, self._ec
        rc.zero_()
        self._op(ck_kernels.restrict, self.num_dofs, [r, agg, rc], False)
        self._coarse_solve_op()()
        self._op(ck_kernels.prolong_add, self.num_dofs, [ec, agg, r, z, scale, self.sc if sc is None else sc], False)

    # -- the product, as lists of launches -------------------------------------------------
    def _op(self, kernel, dim: int, inputs: list, record: bool):
        """A launch now (returns None) or recorded (returns its replay: 2-4 us instead
        of the 15-20 us of packing the arguments of a CG kernel again)."""
        if not record:
            wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)
            return None
        return wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, record_cmd=True).launch

    @staticmethod
    def _now_or_later(fn, record: bool):
        """``fn`` itself when recording (run it with the replays), else run it now."""
        if record:
            return fn
        fn()
        return None

    def _thread_ops(self, t: int, p, y, cm, ck, cc, record: bool) -> list:
        """Thread t's part of y = A p: thread 0 the mass, its springs, cells and
        contacts into y; thread t > 0 its springs into its private buffer."""
        ops = []
        if t:
            y = self._partials[t - 1]
            ops.append(self._now_or_later(y.zero_, record))
        else:
            ops.append(self._op(ik.mass_product, self.num_dofs, [self.mass, p, cm, y], record))
        pairs, n, ks, kg, c = self._spring_ranges[t]
        if pairs.shape[0]:
            ops.append(self._op(ik.spring_product, pairs.shape[0], [pairs, n, ks, kg, c, p, ck, cc, y], record))
        if not t and self.num_cells_total:
            ops.append(self._op(ik.cell_product, self.num_cells_total,
                                [self.model.cells.corners, self.cell_grad, self.cell_kv, self.cell_kp, self.x, p, ck, y],
                                record))
        if not t and self.num_slots:
            ops.append(self._op(ik.contact_product, self.num_slots, [self.contact_jac, p, ck, cc, y], record))
        for fill, grad, coefficient, dot in zip(self._fills if not t else (), self._fill_grad, self._fill_coefficient,
                                                self._fill_dot):
            o, nv = fill.body.offset, fill.body.num_vertices
            ops.append(self._now_or_later(dot.zero_, record))
            ops.append(self._op(ik.volume_dot, nv, [grad, p, o, dot], record))
            ops.append(self._op(ik.pressure_product, nv, [grad, dot, coefficient, ck, o, y], record))
        return [op for op in ops if op is not None]

    def _product_ops(self, p, y, cm, ck, cc, record: bool) -> list:
        """The product y = cm M p + ck K p + cc C p (unfiltered): run now when not
        ``record``, else returned as replays. Threads run their parts at once, then
        the private buffers are added in thread order."""
        if self.threads == 1:
            return self._thread_ops(0, p, y, cm, ck, cc, record)
        if self._pool is None:  # started here, and again after close()
            from .parallel import WorkerPool

            self._pool = WorkerPool(self.threads, name="voxcol-implicit")
        if not record:
            self._pool.run([lambda t=t: self._thread_ops(t, p, y, cm, ck, cc, False) for t in range(self.threads)])
            for partial in self._partials:
                self._op(ik.add_vectors, self.num_dofs, [y, partial], False)
            return []
        parts = [self._thread_ops(t, p, y, cm, ck, cc, True) for t in range(self.threads)]
        jobs = [lambda ops=ops: [op() for op in ops] for ops in parts]
        return [lambda: self._pool.run(jobs)] + [self._op(ik.add_vectors, self.num_dofs, [y, partial], True)
                                                  for partial in self._partials]

    def product(self, p: wp.array, y: wp.array, cm: float, ck: float, cc: float):
        """y = cm M p + ck K p + cc C p (unfiltered), from the assembled data."""
        self._product_ops(p, y, cm, ck, cc, record=False)

    def jacobian_products(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(df/dx p, df/dv p) [N/m * m, N*s/m * m/s] at the current state, for a
        (num_dofs, 3) direction p in the global numbering (bodies in order), with the
        integrator's Jacobian (clamped when ``psd``). Global damping is left out."""
        self.compute_forces()
        self._gather()
        self.assemble(1.0, 1.0, 1.0, spring_forces=False)
        pw = wp.array(np.asarray(p, dtype=np.float32), dtype=wp.vec3, device=self.device)
        y = wp.zeros_like(pw)
        self.product(pw, y, 0.0, 1.0, 0.0)
        kx = -y.numpy().astype(np.float64)
        self.product(pw, y, 0.0, 0.0, 1.0)
        cv = -y.numpy().astype(np.float64)
        return kx, cv

    def global_forces(self) -> np.ndarray:
        """All forces [N] at the current state (no gravity), global numbering."""
        self.compute_forces()
        self._gather()
        return self.f.numpy().astype(np.float64)

    # -- conjugate gradients ------------------------------------------------------------
    def _solve_warp(self, cm, ck, cc, ref_sq):
        from warp.optim.linear import LinearOperator, cg

        d, n = self.device, self.num_dofs
        sim = self

        def matvec(xv, yv, zv, alpha, beta):
            # z = alpha S A S x + beta y
            wp.copy(sim.z, xv)
            wp.launch(ik.mask_vector, dim=n, inputs=[sim.z, sim.mask, 1], device=d)
            sim.product(sim.z, sim.ap, cm, ck, cc)
            wp.launch(ik.masked_axpby, dim=n, inputs=[sim.ap, yv, sim.mask, alpha, beta, zv], device=d)

        scratch = wp.zeros(8, dtype=float, device=d)

        def precond(xv, yv, zv, alpha, beta):
            wp.launch(ik.block_axpby, dim=n, inputs=[sim.pinv, xv, yv, alpha, beta, zv], device=d)
            if sim.coarse:
                sim._coarse_correct(xv, zv, scale=alpha, sc=scratch)

        A = LinearOperator((n, n), wp.vec3, d, matvec)
        M = LinearOperator((n, n), wp.vec3, d, precond)
        # Unknown: the free part y of dv; right-hand side S (b - A dv_start).
        self.product(self.dv, self.ap, cm, ck, cc)
        wp.launch(ik.residual_start, dim=n, device=d,
                  inputs=[self.b, self.ap, self.mask, self.pinv, 0, self.r, self.z, self.p, self.sc])
        y = wp.zeros(n, dtype=wp.vec3, device=d)
        atol = max(self.tolerance * math.sqrt(ref_sq), self.atol)
        it, res, _ = cg(A, self.r, y, tol=None, atol=atol, maxiter=self.max_iterations,
                        M=M, check_every=self.check_every, use_cuda_graph=False)
        wp.launch(ik.add_masked, dim=n, inputs=[self.dv, y, self.mask], device=d)
        rel = float(res) / math.sqrt(ref_sq)
        return int(it), rel, float(res) <= atol * (1.0 + 1e-6)

    # -- the step ------------------------------------------------------------------------
    def _prescribe(self, t0: float, t1: float):
        """dv of driven vertices (velocity over [t0, t1] of their path, minus v0)."""
        h = t1 - t0
        for drv in self.drivers:
            if hasattr(drv, "path") and hasattr(drv, "indices") and h > 0:
                vel = (drv.path.displacement(t1) - drv.path.displacement(t0)) / h
                wp.launch(ik.prescribe_driven, dim=drv.indices.shape[0], device=self.device,
                          inputs=[drv.indices, drv.body.offset, wp.vec3(*vel), self.v, self.dv])

    def implicit_step(self, h: float, *, t0: float | None = None, t1: float | None = None,
                      quasi_static: bool = False) -> tuple[int, float, bool]:
        """One linearly implicit step of size h [s] from the current state (no driver
        update, no clock). quasi_static: start from v = 0 and skip global damping."""
        d, n = self.device, self.num_dofs
        if quasi_static:
            for b in self.bodies:
                b.velocities.zero_()
        self.compute_forces(with_springs=False)
        self._gather()
        beta = 0.0 if quasi_static else self.damping
        cm, ck, cc = 1.0 + h * beta, h * h, h
        self.assemble(cm, ck, cc)  # adds the spring forces into f
        # K v0 for the right-hand side.
        self.product(self.v, self.ap, 0.0, 1.0, 0.0)
        wp.launch(ik.rhs, dim=n, device=d,
                  inputs=[self.f, self.mass, self.v, self.ap, wp.vec3(*self.gravity), beta, h, self.b])
        # Start values: prescribed dv on constrained vertices, previous dv on free ones.
        if self.warm_start and not quasi_static:
            wp.copy(self.dv, self.dv_prev)
            wp.launch(ik.mask_vector, dim=n, inputs=[self.dv, self.mask, 1], device=d)
        else:
            self.dv.zero_()
        if t0 is not None and t1 is not None:
            self._prescribe(t0, t1)
        it, res, ok = self._cg(cm, ck, cc, warm=self.warm_start and not quasi_static)
        if quasi_static:
            self._limit_step(h)
        wp.launch(ik.integrate, dim=n, inputs=[self.x, self.v, self.dv, self.mask, h], device=d)
        wp.copy(self.dv_prev, self.dv)
        return it, res, ok

    def _retake_step(self, before, h: float, factor: float):
        """Back to the positions ``before`` the step, then the step's dv times ``factor``."""
        d, n = self.device, self.num_dofs
        for b, x0 in zip(self.bodies, before):
            wp.copy(b.positions, x0)
            b.velocities.zero_()
        self._gather()
        wp.launch(ik.scale_vectors, dim=n, inputs=[self.dv, factor], device=d)
        wp.launch(ik.integrate, dim=n, inputs=[self.x, self.v, self.dv, self.mask, h], device=d)
        for b in self.bodies:
            b.velocities.zero_()

    def quasi_static_step_limit(self) -> float:
        """Largest vertex move [m] of one quasi-static step: half the smallest contact
        radius (a vertex that moves farther in one linear step can pass its partner
        before the next detection), else half the smallest lattice spacing."""
        lengths = [c.radius for c in self.collisions] or [float(b.spacing) for b in self.bodies]
        return 0.5 * min(lengths)

    def _limit_step(self, h: float):
        """Scale the free vertices' dv so that no vertex moves more than the step limit:
        a Newton step on the elastic energy may overshoot far where the contact set
        changes (one read of a device scalar)."""
        d, n = self.device, self.num_dofs
        self._norms.zero_()
        wp.launch(ik.max_free_length, dim=n, inputs=[self.dv, self.mask, self._norms], device=d)
        move = h * float(self._norms.numpy()[0])
        limit = self.quasi_static_step_limit()
        if move > limit:
            wp.launch(ik.scale_vectors, dim=n, inputs=[self.dv, limit / move], device=d)

    def _cg(self, cm, ck, cc, warm: bool):
        """Reference norm from the prescribed part alone, then CG from the start value."""
        d, n = self.device, self.num_dofs
        # |S (b - A z_p)|^2, z_p = the constrained part of dv.
        wp.copy(self.z, self.dv)
        wp.launch(ik.mask_vector, dim=n, inputs=[self.z, self.mask, 0], device=d)
        wp.launch(ik.zero_scalars, dim=1, inputs=[self.sc, self.count], device=d)
        self.product(self.z, self.ap, cm, ck, cc)
        wp.launch(ik.residual_start, dim=n, device=d,
                  inputs=[self.b, self.ap, self.mask, self.pinv, 1, self.r, self.z, self.p, self.sc])
        ref_sq = float(self.sc.numpy()[4])
        if not ref_sq > self.atol ** 2:
            wp.launch(ik.mask_vector, dim=n, inputs=[self.dv, self.mask, 0], device=d)
            return 0, 0.0, True
        if self.solver == "warp":
            return self._solve_warp(cm, ck, cc, ref_sq)
        if warm:
            wp.launch(ik.zero_scalars, dim=1, inputs=[self.sc, self.count], device=d)
            self.product(self.dv, self.ap, cm, ck, cc)
            wp.launch(ik.residual_start, dim=n, device=d,
                      inputs=[self.b, self.ap, self.mask, self.pinv, 0, self.r, self.z, self.p, self.sc])
        else:
            wp.launch(ik.zero_scalars, dim=1, inputs=[self.sc, self.count], device=d)
            wp.launch(ik.residual_start, dim=n, device=d,
                      inputs=[self.b, self.ap, self.mask, self.pinv, 0, self.r, self.z, self.p, self.sc])
        if self.coarse:
            self._coarse_correct(self.r, self.z)
            wp.copy(self.p, self.z)
        tol_sq = max(self.tolerance ** 2 * ref_sq, self.atol ** 2)
        rr = float(self.sc.numpy()[3])
        if rr <= tol_sq:
            return 0, math.sqrt(rr / ref_sq), True
        # One iteration's launches, recorded once per solve and replayed.
        iteration = [self._op(ik.cg_roll, 1, [self.sc], True)]
        iteration += self._product_ops(self.p, self.ap, cm, ck, cc, record=True)
        iteration.append(self._op(ik.filter_dot, n, [self.ap, self.p, self.mask, self.sc], True))
        if self.coarse:  # the steps of _coarse_correct, fused into the update and the direction
            from .kernels import coarse as ck_kernels

            agg, rc, ec = self._aggregate, self._rc, self._ec
            iteration.append(rc.zero_)
            iteration.append(self._op(ck_kernels.cg_update_restrict, n, [self.p, self.ap, self.pinv, self.sc, self.dv,
                                                                         self.r, self.z, agg, rc], True))
            iteration.append(self._coarse_solve_op())
            iteration.append(self._op(ck_kernels.coarse_dot, 1, [rc, ec, self.sc], True))
            iteration.append(self._op(ck_kernels.cg_direction_prolong, n, [self.z, ec, agg, self.sc, self.p], True))
        else:
            iteration.append(self._op(ik.cg_update, n, [self.p, self.ap, self.pinv, self.sc, self.dv, self.r,
                                                        self.z], True))
            iteration.append(self._op(ik.cg_direction, n, [self.z, self.sc, self.p], True))
        iteration.append(self._op(ik.cg_record, 1, [self.sc, self.hist, self.count], True))
        it = 0
        while it < self.max_iterations:
            for op in iteration:
                op()
            it += 1
            if it % self.check_every == 0 or it == self.max_iterations:
                rr = float(self.sc.numpy()[3])
                if rr <= tol_sq:
                    break
        hist = self.hist.numpy()[: min(it, len(self.hist))]
        ok = np.flatnonzero(hist <= tol_sq)
        if len(ok):
            return int(ok[0]) + 1, math.sqrt(float(hist[ok[0]]) / ref_sq), True
        return it, math.sqrt(float(hist[-1]) / ref_sq), False

    def _record(self, it: int, res: float, ok: bool):
        self.last_iterations, self.last_residual, self.converged = it, res, ok
        self.total_iterations += it
        self.steps_done += 1
        self.iterations_in_frame += it
        self.steps_in_frame += 1
        self.max_iterations_in_frame = max(self.max_iterations_in_frame, it)
        self.max_residual_in_frame = max(self.max_residual_in_frame, res)
        if not ok:
            self.total_failures += 1
            self.failures_in_frame += 1
            self.converged_in_frame = False

    def _reset_frame(self):
        self.steps_in_frame = 0
        self.iterations_in_frame = 0
        self.max_iterations_in_frame = 0
        self.max_residual_in_frame = 0.0
        self.failures_in_frame = 0
        self.converged_in_frame = True

    def substep(self):
        """One implicit time step dt, then the drivers (as the explicit step)."""
        t0 = self.time
        t1 = (self.substeps_done + 1) * self.dt
        it, res, ok = self.implicit_step(self.dt, t0=t0, t1=t1)
        self._record(it, res, ok)
        self.substeps_done += 1
        self.time = self.substeps_done * self.dt
        for drv in self.drivers:
            drv.apply(t0, self.time)
        self._sample_end_of_step()

    def step(self, substeps: int = 1):
        """Advance ``substeps`` time steps; the frame counters restart here, and the
        coarse matrix of the preconditioner is rebuilt at the first of them every
        ``coarse_refresh`` calls (between rebuilds it is a fixed SPD matrix: a valid
        preconditioner, if a staler one)."""
        self._reset_frame()
        self._frames_since_coarse += 1
        if self._frames_since_coarse >= self.coarse_refresh:
            self._coarse_stale = True
            self._frames_since_coarse = 0
        super().step(substeps)
        if self.failures_in_frame:
            log.warning("implicit step: CG did not reach relative residual %.3g in %d of %d steps "
                        "(worst %.3g, cap %d iterations); raise max_iterations or lower dt",
                        self.tolerance, self.failures_in_frame, substeps, self.max_residual_in_frame,
                        self.max_iterations)

    # -- quasi-static -------------------------------------------------------------------
    def residual_force(self) -> tuple[float, float]:
        """(max, 2-norm) of the net force [N] (gravity included) on the free vertices
        at the current state."""
        self.compute_forces()
        self._gather()
        self._norms.zero_()
        wp.launch(ik.free_force_norms, dim=self.num_dofs, device=self.device,
                  inputs=[self.f, self.mass, wp.vec3(*self.gravity), self.mask, self._norms])
        m, s = self._norms.numpy()
        return float(m), math.sqrt(float(s))

    def solve_equilibrium(self, tol: float = 1.0e-4, max_steps: int = 50, *, h: float | None = None,
                          time: float | None = None) -> dict:
        """Quasi-static load step: implicit steps of size h from rest until the largest
        net force on a free vertex is below ``tol`` [N] (or ``max_steps``).

        time: first move the drivers to this time [s] (the load step) and hold them;
        h: step [s] (default 1 s: with M/h^2 small each step is a Newton step on the
        elastic energy, regularised by the mass). Velocities are zero at the end.
        Returns {"steps", "iterations", "residual_N", "residual_history_N",
        "converged", "cg_converged"}.
        """
        tol = _checks.positive("tol", tol)
        max_steps = _checks.positive_int("max_steps", max_steps)
        h = 1.0 if h is None else _checks.positive("h", h)
        if time is not None and time != self.time:
            for drv in self.drivers:
                drv.apply(self.time, time)
            self.time = float(time)
        self._reset_frame()
        self._coarse_stale = True
        for b in self.bodies:  # from rest: the drivers' move leaves their velocities set
            b.velocities.zero_()
        history = []
        iterations = 0
        cg_ok = True
        res, norm = self.residual_force()
        history.append(res)
        steps = 0
        before = [wp.empty_like(b.positions) for b in self.bodies]
        while res > tol and steps < max_steps:
            for b, x0 in zip(self.bodies, before):
                wp.copy(x0, b.positions)
            it, cg_res, ok = self.implicit_step(h, quasi_static=True)
            self._record(it, cg_res, ok)
            iterations += it
            cg_ok = cg_ok and ok
            steps += 1
            for b in self.bodies:
                b.velocities.zero_()
            new_res, new_norm = self.residual_force()
            # Backtracking: where the contact set or the fill's push switches within a
            # step, the linear step can overshoot; halve it while the net force grows.
            for _ in range(MAX_BACKTRACKS):
                if new_norm <= BACKTRACK_GROWTH * norm:
                    break
                self._retake_step(before, h, 0.5)
                new_res, new_norm = self.residual_force()
            res, norm = new_res, new_norm
            history.append(res)
        for b in self.bodies:
            b.velocities.zero_()
        self._sample_end_of_step()
        self.last_iterations = iterations
        return {"steps": steps, "iterations": iterations, "residual_N": res, "residual_history_N": history,
                "converged": res <= tol, "cg_converged": cg_ok}

