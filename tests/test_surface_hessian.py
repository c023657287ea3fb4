"""The exact Hessian of the surface contact energy (voxcol.kernels.surface_hessian).

References: central finite differences of a float64 numpy force of the same rule
(closest point by Ericson's regions, signed distance, f(g) (n, -w_k n)) in every
region of the closest point, numpy's eigendecomposition for the PSD projection, the
force of the same contact through either of two triangles that share its closest
edge, and central differences of the whole operator's product on a pressed pair."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from voxcol.collision.surface import incident_triangles
from voxcol.implicit import ImplicitSimulator
from voxcol.implicit.multigrid import Multigrid
from voxcol.kernels import surface as surface_kernels
from voxcol.kernels import surface_hessian as sh
from voxcol.scene import load_scene

K, DELTA = 300.0, 1.0e-3  # [N/m], [m]


def _law(k=K, delta=DELTA):
    law = surface_kernels.SurfaceLaw()
    law.stiffness, law.damping, law.friction, law.slip_speed, law.thickness = k, 0.0, 0.0, 1e-3, delta
    return law


def _side(triangles, num_vertices, device):
    offsets, incident = incident_triangles(np.asarray(triangles), num_vertices)
    s = surface_kernels.TriangleSide()
    s.triangles = wp.array(np.asarray(triangles, np.int32), dtype=wp.vec3i, device=device)
    s.incident_offsets = wp.array(offsets, dtype=wp.int32, device=device)
    s.incident = wp.array(incident, dtype=wp.int32, device=device)
    return s


def _probe(verts, triangles, points, tri_ids, device):
    """(forces (P, 4, 3), Hessian (P, 12, 12), projected (P, 12, 12), regions (P,)) of
    each point against its triangle, float64 copies of the kernel's float32."""
    n = len(points)
    forces = wp.zeros((n, 4), dtype=wp.vec3, device=device)
    hess = wp.zeros(n, dtype=sh.mat1212, device=device)
    proj = wp.zeros(n, dtype=sh.mat1212, device=device)
    region = wp.zeros(n, dtype=wp.int32, device=device)
    wp.launch(sh.probe_contacts, dim=n, device=device,
              inputs=[_side(triangles, len(verts), device), wp.array(np.asarray(verts, np.float32), dtype=wp.vec3,
                                                                     device=device),
                      wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=device),
                      wp.array(np.asarray(tri_ids, np.int32), dtype=wp.int32, device=device), _law(), forces, hess,
                      proj, region])
    return (forces.numpy().astype(np.float64), hess.numpy().astype(np.float64), proj.numpy().astype(np.float64),
            region.numpy())


def _closest_weights(x, a, b, c):
    """Barycentric weights of the closest point of triangle (a, b, c) to x (float64)."""
    ab, ac = b - a, c - a
    d1, d2 = ab @ (x - a), ac @ (x - a)
    if d1 <= 0 and d2 <= 0:
        return np.array([1.0, 0.0, 0.0])
    d3, d4 = ab @ (x - b), ac @ (x - b)
    if d3 >= 0 and d4 <= d3:
        return np.array([0.0, 1.0, 0.0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        v = d1 / (d1 - d3)
        return np.array([1 - v, v, 0.0])
    d5, d6 = ab @ (x - c), ac @ (x - c)
    if d6 >= 0 and d5 <= d6:
        return np.array([0.0, 0.0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        w = d2 / (d2 - d6)
        return np.array([1 - w, 0.0, w])
    va = d3 * d6 - d5 * d4
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return np.array([0.0, 1 - w, w])
    v, w = vb / (va + vb + vc), vc / (va + vb + vc)
    return np.array([1 - v - w, v, w])


def _force(y):
    """The rule's force (12,) [N] on (x, a, b, c) of a lone triangle (its every
    pseudo-normal is its face normal), float64."""
    x, a, b, c = y.reshape(4, 3)
    w = _closest_weights(x, a, b, c)
    r = x - w @ np.array([a, b, c])
    face = np.cross(b - a, c - a)
    d = np.linalg.norm(r) * np.sign(r @ face)
    n = r / d
    g = DELTA - d
    f = 0.0 if g <= 0 else (K * g * g / (2 * DELTA) if g <= DELTA else K * (g - DELTA / 2))
    return np.concatenate([f * n, -w[0] * f * n, -w[1] * f * n, -w[2] * f * n])


def _fd_hessian(y, step=1e-8):
    """-dF/dy by central differences [N/m]: truncation (step/|d|)^2 ~ 1e-9 relative,
    rounding 1e-16 |F| / step, both far below the float32 kernel's error."""
    out = np.zeros((12, 12))
    for j in range(12):
        e = np.zeros(12)
        e[j] = step
        out[:, j] = -(_force(y + e) - _force(y - e)) / (2 * step)
    return out


TRIANGLE = np.array([[0.0, 0.0, 0.0], [6e-3, 0.5e-3, 0.3e-3], [1.5e-3, 5e-3, -0.4e-3]])  # [m]


def _region_points():
    """Points over the face, beyond each edge and each corner, 0.4 mm outside and
    0.3 mm inside the plane: (points, names, expected regions)."""
    t = TRIANGLE
    normal = np.cross(t[1] - t[0], t[2] - t[0])
    normal /= np.linalg.norm(normal)
    centre = t.mean(axis=0)

    def in_plane(v):
        v = v - (v @ normal) * normal
        return v / np.linalg.norm(v)

    points, names, regions = [], [], []
    for height in (4e-4, -3e-4):
        points.append(centre + 1e-3 * in_plane(t[1] - centre) + height * normal)
        names.append(f"face {height:+g}")
        regions.append(0)
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            mid = 0.6 * t[i] + 0.4 * t[j]
            e = (t[j] - t[i]) / np.linalg.norm(t[j] - t[i])
            out = mid - centre
            out = in_plane(out - (out @ e) * e)
            points.append(mid + 3e-4 * out + height * normal)
            names.append(f"edge {k} {height:+g}")
            regions.append(1 + k)
            points.append(t[k] + 3e-4 * in_plane(t[k] - centre) + height * normal)
            names.append(f"corner {k} {height:+g}")
            regions.append(4 + k)
    return np.array(points), names, np.array(regions)


def test_hessian_equals_finite_differences_of_the_force_in_every_region(device):
    points, names, regions = _region_points()
    forces, hess, proj, got_regions = _probe(TRIANGLE, [[0, 1, 2]], points, np.zeros(len(points)), device)
    assert np.array_equal(got_regions, regions)  # the cases cover the 7 regions, both sides
    for i, name in enumerate(names):
        y = np.concatenate([points[i], TRIANGLE.reshape(-1)])
        ref_f = _force(y)
        ref_h = _fd_hessian(y)
        scale = np.abs(ref_h).max()
        # float32 kernel against float64: measured <= 1.8e-6 of the largest entry
        # (Hessian) and 1.4e-6 (force); a wrong term (the edge's e v^T for v e^T
        # gave 5e-2) or the fixed-normal Jacobian (0.3-1.0) is far outside.
        np.testing.assert_allclose(hess[i], ref_h, atol=2e-5 * scale, err_msg=name)
        np.testing.assert_allclose(forces[i].reshape(-1), ref_f, atol=2e-5 * np.abs(ref_f).max(), err_msg=name)
        # The Hessian is translation-free: the rows of each coordinate sum to zero.
        np.testing.assert_allclose(hess[i].reshape(12, 4, 3).sum(axis=1), 0.0, atol=2e-5 * scale, err_msg=name)


def test_the_projection_is_psd_and_leaves_a_psd_hessian_as_it_is(device):
    points, names, regions = _region_points()
    _, hess, proj, _ = _probe(TRIANGLE, [[0, 1, 2]], points, np.zeros(len(points)), device)
    untouched = 0
    for i, name in enumerate(names):
        scale = np.abs(hess[i]).max()
        np.testing.assert_allclose(proj[i], proj[i].T, atol=1e-6 * scale, err_msg=name)
        low = np.linalg.eigvalsh(0.5 * (proj[i] + proj[i].T)).min()
        # Jacobi in float32: measured >= -1.3e-7 of the largest entry.
        assert low >= -1e-6 * scale, (name, low)
        if np.linalg.eigvalsh(hess[i]).min() >= -1e-6 * scale:  # PSD already: a corner from inside
            np.testing.assert_array_equal(proj[i], hess[i], err_msg=name)
            untouched += 1
        else:
            assert np.abs(proj[i] - hess[i]).max() > 1e-3 * scale, name
    assert untouched == 3  # the three corners from inside (k n n^T + f/|d| (I - n n^T))


def test_the_projection_equals_numpys_eigendecomposition(device):
    """Random symmetric 9x9 (some PSD already): V max(L, 0) V^T by numpy, float64."""
    rng = np.random.default_rng(3)
    mats = []
    for k in range(24):
        a = rng.normal(size=(9, 9)) * 10.0 ** rng.uniform(-2, 3)
        a = a + a.T if k % 3 else a @ a.T
        mats.append(a)
    mats = np.array(mats)
    src = wp.array(mats.astype(np.float32), dtype=sh.mat99, device=device)
    out = wp.zeros_like(src)
    wp.launch(sh.probe_projection, dim=len(mats), inputs=[src, out], device=device)
    got = out.numpy().astype(np.float64)
    for a, g in zip(mats.astype(np.float32).astype(np.float64), got):
        lam, vec = np.linalg.eigh(a)
        ref = (vec * np.maximum(lam, 0.0)) @ vec.T
        # float32 Jacobi: measured 1.8e-6 of the largest eigenvalue.
        np.testing.assert_allclose(g, ref, atol=1e-5 * np.abs(lam).max())


@pytest.mark.parametrize("ridge", [0.0, 1.5e-3], ids=["flat", "ridge"])
def test_a_tie_between_two_triangles_gives_one_force(device, ridge):
    """Two triangles sharing the edge (1, 2), flat or folded into a ridge: a point over
    the shared edge (in both triangles' edge region), one exactly on it (d = 0) and
    ones 1e-9 m to either side give the same force on every vertex through either
    triangle -- n, d and w belong to the edge, not to the triangle picked."""
    verts = np.array([[0.0, 0.0, 0.0], [4e-3, -2e-3, ridge], [4e-3, 3e-3, ridge], [8e-3, 0.5e-3, 0.0]])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    mid = 0.55 * verts[1] + 0.45 * verts[2]
    up = np.array([0.0, 0.0, 1.0])
    points = [mid + 4e-4 * up, mid, mid + 4e-4 * up + [1e-9, 0, 0], mid + 4e-4 * up - [1e-9, 0, 0],
              mid - 2e-4 * up]
    if ridge:
        points = points[:4]  # below a ridge the closest point is on a face, a different one for each triangle
    points = np.array(points)
    per_vertex = []
    for t in range(2):
        forces, _, _, regions = _probe(verts, tris, points, np.full(len(points), t), device)
        f = np.zeros((len(points), 5, 3))
        f[:, 4] = forces[:, 0]  # the point
        for k in range(3):
            np.add.at(f, (slice(None), tris[t][k]), forces[:, k + 1])
        per_vertex.append(f)
        assert np.all(np.abs(f).max(axis=(1, 2)) > 1e-3)  # every case is in contact
    # float32 of the two triangles' arithmetic: measured 9e-7 of the force on the
    # flat pair (where one triangle calls a point's region its face, the other the
    # edge) and 0 on the ridge; a face normal instead of the edge's pseudo-normal
    # (the ridge's faces tilt 21 degrees) would be 0.36 off.
    np.testing.assert_allclose(per_vertex[0], per_vertex[1], atol=5e-6 * np.abs(per_vertex[0]).max())


MINI = (Path(__file__).parent / "data" / "mini.toml").read_text()


def _mini_in_contact(tmp_path, **kw):
    """The mini scene with the surface rule, pressed in, then a simulator on its
    bodies and contacts (``kw``: its preconditioner) assembled with the exact,
    projected contact Hessian."""
    p = tmp_path / "mini.toml"
    p.write_text(MINI)
    world = load_scene(p, ["simulation.integrator=implicit", "simulation.substeps=5",
                           "collisions.touch.eliminator=surface", "collisions.touch.stiffness=400.0",
                           # just above the block (the line rule's scene starts it 5 mm off)
                           "bodies.pusher.center=[0.0, 0.0, 0.0051]"]).build()
    for _ in range(12):  # the pusher presses into the block
        world.simulator.step(5)
    s = world.simulator
    sim = ImplicitSimulator(s.bodies, s.collisions, s.drivers, dt=s.dt, **kw)
    sim.operator.exact_contact_hessian = True
    sim.compute_forces(with_springs=False)
    coefficients = (1.0, sim.dt ** 2, sim.dt)
    sim.assemble(*coefficients)
    assert (sim.operator.contact_jac.full.numpy() != 0).sum() >= 4  # contacts carry block matrices
    return sim, coefficients


def _dense_operator(sim, coefficients) -> np.ndarray:
    """The matrix-free product as a dense matrix, a column per unit vector."""
    n = 3 * sim.num_dofs
    y = wp.zeros(sim.num_dofs, dtype=wp.vec3, device=sim.device)
    out = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n, np.float32)
        e[j] = 1.0
        sim.product(wp.array(e.reshape(-1, 3), dtype=wp.vec3, device=sim.device), y, *coefficients)
        out[:, j] = y.numpy().reshape(-1)
    return out


def test_the_product_with_exact_hessians_is_symmetric_and_its_consumers_agree(tmp_path):
    """With the exact contact Hessian the operator is symmetric positive definite, its
    block diagonal is the product's, and the multigrid's fine matrix (triplets) equals
    the product on the free vertices."""
    sim, coefficients = _mini_in_contact(tmp_path, preconditioner="multigrid", multigrid_coarse_unknowns=30)
    a = _dense_operator(sim, coefficients)
    scale = np.abs(a).max()
    free = np.repeat(sim.mask.numpy() > 0, 3)
    # float32 blocks: measured asymmetry 4e-8 of the largest entry, the diagonal and
    # the fine matrix 7e-8 off; the exact Hessian moves entries by 2e-2 of it.
    np.testing.assert_allclose(a, a.T, atol=1e-5 * scale)
    assert np.linalg.eigvalsh(0.5 * (a + a.T))[0] > 0
    diag = sim.pdiag.numpy().astype(np.float64)
    for i in np.flatnonzero(sim.mask.numpy() > 0):
        np.testing.assert_allclose(diag[i], a[3 * i:3 * i + 3, 3 * i:3 * i + 3], atol=1e-5 * scale)
    fine = Multigrid._dense(sim.operator.coarse_level.levels[0].a)
    np.testing.assert_allclose(fine[np.ix_(free, free)], a[np.ix_(free, free)], atol=1e-5 * scale)


def test_the_two_level_coarse_matrix_takes_the_exact_hessians(tmp_path):
    """P^T S A S P of the product (exact contact Hessians in A) is the two-level
    method's coarse matrix."""
    sim, coefficients = _mini_in_contact(tmp_path, preconditioner="two_level", coarse=2)
    level = sim.operator.coarse_level
    agg = level.aggregate.numpy()
    P = np.zeros((3 * sim.num_dofs, 3 * level.num_aggregates))
    for i in np.flatnonzero(agg >= 0):
        for d in range(3):
            P[3 * i + d, 3 * agg[i] + d] = 1.0
    ref = P.T @ _dense_operator(sim, coefficients) @ P
    # float32 sums in another order: measured 9e-8 of the largest entry with the
    # surface rule's default a_thickness, half the thickness (5e-8 with one thickness
    # both ways); 2e-5 leaves room for other orders and CUDA.
    np.testing.assert_allclose(level.matrix.numpy().astype(np.float64), ref, atol=2e-5 * np.abs(ref).max())
