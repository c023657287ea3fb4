"""What any contact rule can give on the validation's lattice: a rigid frictionless flat punch
(radius a = 10 mm) pressed d = 0.5 mm into `voxcol validate indentation`'s slab (E = 10 kPa,
a/H = 0.2, 120 mm wide, bottom fixed), its springs linearised at rest, each contact treatment
solved exactly (no penalty, no band) through the compliance of the slab's top z-DOFs:

  V  node to surface, the slab's side only: every slab vertex under the disk at most at -d
     (the "surface" rule's slab-vertex pass alone; the punch's rim may cut the slab's triangles)
  T  V, and the punch's face above the slab's piecewise-linear surface everywhere (its rim
     points over the slab's triangles: both passes, as the "surface" rule has them)
  M  standard mortar: the slab's weighted gaps over the disk, int N_i g dA >= 0 (weak
     non-penetration: the punch's rim may dip into the slab between the slab's vertices)

and the ratio to Sneddon and Hayes as `voxcol.bench.validation` computes it (the depth the
slab's top vertices within 0.7 a sink). Needs scipy (`pip install scipy`; not a dependency
of voxcol).

    .venv/bin/python tools/contact_bounds.py [SPACINGS [MODES]]   e.g. 0.005,0.0033 VTM

Measured (2026-12-24): 5 mm V 0.935, T 1.304, M 1.201; 3.3 mm V 0.960, T 1.197, M 1.151;
2.5 mm V 0.940, T 1.162, M 1.116. The "surface" rule itself reads 1.143-1.189 at 5 mm (README,
"Validation"): between V and T, as a penalty rule with a band must.
"""

import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
import warp as wp
from scipy.optimize import minimize

from voxcol import lattice
from voxcol.bench.validation import A_OVER_H, sneddon_hayes_force
from voxcol.materials import Material

RADIUS, YOUNGS = 0.01, 1.0e4  # [m], [Pa]: the validation's punch and slab
DEPTH = 5.0e-4  # [m]; the problem is linear, the ratio does not depend on it
RIM_POINTS = 1440  # T: points on the punch's rim
MORTAR_SAMPLES = 40  # M: quadrature samples per spacing across the disk


def slab_stiffness(h):
    """The validation slab and its springs' stiffness matrix at rest (3n x 3n)."""
    s = lattice.slab((12 * RADIUS, 12 * RADIUS, RADIUS / A_OVER_H), h,
                     Material("homogeneous", youngs_modulus=YOUNGS, density=1000.0), fix_bottom=True, name="slab")
    x = s.rest_positions.numpy().astype(np.float64)
    pairs, k = s.spring_pairs_np, s.springs.stiffness.numpy().astype(np.float64)
    d = x[pairs[:, 1]] - x[pairs[:, 0]]
    n = d / np.linalg.norm(d, axis=1)[:, None]
    block = k[:, None, None] * n[:, :, None] * n[:, None, :]
    rows, cols, vals = [], [], []
    for i, j, sign in ((0, 0, 1.0), (1, 1, 1.0), (0, 1, -1.0), (1, 0, -1.0)):
        for p in range(3):
            for q in range(3):
                rows.append(3 * pairs[:, i] + p)
                cols.append(3 * pairs[:, j] + q)
                vals.append(sign * block[:, p, q])
    size = 3 * len(x)
    K = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size))
    return s, x, K


def compliance(s, K, cand):
    """G[i, j]: the z-displacement of top vertex cand[i] under a unit z-force on cand[j] [m/N]."""
    fixed = np.flatnonzero(np.repeat(s.fixed_np, 3))
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    where = -np.ones(K.shape[0], dtype=np.int64)
    where[free] = np.arange(len(free))
    Kf = K[free][:, free].tocsc()
    rhs = np.zeros((len(free), len(cand)))
    rhs[where[3 * cand + 2], np.arange(len(cand))] = 1.0
    if len(free) < 30_000:  # a direct factor fits; at 3.3 mm SuperLU's fill took 8 GB
        sol = spl.splu(Kf).solve(rhs)
    else:
        dinv = 1.0 / Kf.diagonal()
        pre = spl.LinearOperator(Kf.shape, matvec=lambda v: dinv * v)
        sol = np.empty_like(rhs)
        for c in range(len(cand)):
            sol[:, c], info = spl.cg(Kf, rhs[:, c], rtol=1e-10, maxiter=50_000, M=pre)
            if info:
                raise RuntimeError(f"CG did not converge for column {c}")
    G = sol[where[3 * cand + 2]]
    return 0.5 * (G + G.T)


def barycentric_2d(p, tri_xy):
    a, b, c = tri_xy[:, 0], tri_xy[:, 1], tri_xy[:, 2]
    v0, v1, v2 = b - a, c - a, p[None, :] - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def solve_contact(A, b):
    """min 1/2 l A l - b l over l >= 0 (the contact multipliers)."""
    r = minimize(lambda lam: (0.5 * lam @ A @ lam - b @ lam, A @ lam - b), np.zeros(len(b)), jac=True,
                 method="L-BFGS-B", bounds=[(0.0, None)] * len(b),
                 options=dict(maxiter=20_000, ftol=1e-15, gtol=1e-13))
    return r.x


def run(h, modes="VTM", out=print):
    t0 = time.perf_counter()
    s, x, K = slab_stiffness(h)
    tris = s.surface_triangles_np
    z_top = x[:, 2].max()
    tris = tris[np.all(np.abs(x[tris][:, :, 2] - z_top) < 1e-9, axis=1)]
    top = np.unique(tris)
    cand = top[np.hypot(x[top, 0], x[top, 1]) < RADIUS + 1.6 * h]
    column = {v: c for c, v in enumerate(cand)}
    G = compliance(s, K, cand)
    r_cand = np.hypot(x[cand, 0], x[cand, 1])
    under = r_cand < 0.7 * RADIUS
    tris = tris[np.all(np.isin(tris, cand), axis=1)]
    txy = x[tris][:, :, :2]
    lo, hi = txy.min(axis=1), txy.max(axis=1)

    def interpolation_rows(points):  # each point's row of P1 weights over cand
        R = np.zeros((len(points), len(cand)))
        for i, p in enumerate(points):
            near = np.flatnonzero(np.all((p >= lo - 1e-12) & (p <= hi + 1e-12), axis=1))
            w = barycentric_2d(p, txy[near])
            t = near[np.flatnonzero(np.all(w >= -1e-9, axis=1))[0]]
            w = barycentric_2d(p, txy[t:t + 1])[0]
            for corner in range(3):
                R[i, column[tris[t, corner]]] += w[corner]
        return R

    rows = {}
    if "V" in modes or "T" in modes:
        rows["V"] = np.eye(len(cand))[r_cand <= RADIUS * (1.0 + 1e-9)]
    if "T" in modes:
        th = np.linspace(0.0, 2.0 * np.pi, RIM_POINTS, endpoint=False)
        rows["T"] = np.vstack([rows["V"], interpolation_rows(RADIUS * np.stack([np.cos(th), np.sin(th)], axis=1))])
    if "M" in modes:
        dq = h / MORTAR_SAMPLES
        g = np.arange(-RADIUS, RADIUS, dq) + 0.5 * dq
        X, Y = np.meshgrid(g, g)
        samples = np.stack([X.ravel(), Y.ravel()], axis=1)
        W = interpolation_rows(samples[np.hypot(samples[:, 0], samples[:, 1]) <= RADIUS])
        D = W.sum(axis=0)
        keep = D > 0.0
        rows["M"] = (W.T @ W)[keep] / D[keep][:, None]  # weighted gaps, each row over its own weight
    results = {}
    for mode in modes:
        R = rows[mode]
        lam = solve_contact(R @ G @ R.T, DEPTH * np.ones(len(R)))  # R u <= -d, u = G f, f = -R^T lam
        u = G @ (-R.T @ lam)
        force, depth = float(lam @ R.sum(axis=1)), float(-u[under].mean())
        results[mode] = force / sneddon_hayes_force(RADIUS, YOUNGS, depth)
        out(f"h = {h * 1e3:.2f} mm  {mode}: F = {force:.4f} N, depth {depth * 1e3:.4f} mm, "
            f"ratio {results[mode]:.3f}")
    out(f"  ({time.perf_counter() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    wp.config.quiet = True
    spacings = [float(v) for v in (sys.argv[1] if len(sys.argv) > 1 else "0.005").split(",")]
    for spacing in spacings:
        run(spacing, sys.argv[2] if len(sys.argv) > 2 else "VTM")
