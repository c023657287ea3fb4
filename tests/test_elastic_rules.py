"""The elastic rules (springs, cell volume terms, fill pressure) each give the force,
the implicit Jacobian and the energy from one ``wp.func``: the force is minus the
finite-difference gradient of the energy kernel, and the Jacobian kernels' product is
the finite-difference derivative of the force kernel (``psd`` off, where it is exact).
References are central differences and float64 numpy, never the kernels themselves."""

import numpy as np
import pytest
import warp as wp

from voxcol import Body, Material, lattice
from voxcol.body import kuhn_volume_gradients, signed_volume
from voxcol.drivers import FillSchedule, InflationDriver
from voxcol.implicit import ImplicitSimulator
from voxcol.kernels import cells as ck
from voxcol.kernels import implicit as ik
from voxcol.kernels import pressure as pk
from voxcol.kernels import springs as sk

# -- springs -----------------------------------------------------------------------------
K = 120.0  # [N/m]
REST = 0.01  # [m]
LAW_PARAMETERS = {"linear": {}, "cubic": {"cubic_coefficient": 8.0}, "exponential": {"exponential_rate": 6.0},
                  "bilinear": {"knee_strain": 0.08, "knee_stiffness_ratio": 4.0}}
LAWS = {name: Material(law=name, **kw) for name, kw in LAW_PARAMETERS.items()}
# Away from the bilinear knee (0.08) and the exponential's switch at 0, where the
# slope has a kink a central difference would straddle.
STRAINS = (-0.3, -0.12, 0.04, 0.2, 0.4)


def spring_body(law, strain, device, damping=0.0, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    x0 = np.array([0.02, -0.01, 0.03])
    x = np.array([x0, x0 + REST * (1.0 + strain) * n])
    mat = LAWS[law]
    return Body(x, [0.1, 0.2], [[0, 1]], [REST], [K], [damping], np.zeros((0, 3), int),
                laws=[mat.law_id], law_params=[mat.law_params], device=device)


def spring_forces(body, x, v=None):
    body.positions.assign(x.astype(np.float32))
    if v is not None:
        body.velocities.assign(v.astype(np.float32))
    body.forces.zero_()
    wp.launch(sk.accumulate_spring_forces, dim=body.num_springs, inputs=[body.springs, body.positions,
              body.velocities], outputs=[body.forces], device=body.device)
    return body.forces.numpy().astype(np.float64)


def spring_energy(body, x):
    body.positions.assign(x.astype(np.float32))
    e = wp.zeros(body.num_springs, dtype=float, device=body.device)
    wp.launch(sk.spring_energies, dim=body.num_springs, inputs=[body.springs, body.positions], outputs=[e],
              device=body.device)
    return float(e.numpy().astype(np.float64).sum())


def fd_gradient(energy, x, h):
    """Central differences of a scalar energy [J] over every coordinate of x [m]."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        d = np.zeros_like(x)
        d[idx] = h
        g[idx] = (energy(x + d) - energy(x - d)) / (2 * h)
    return g


@pytest.mark.parametrize("law", LAWS)
def test_spring_force_is_minus_the_energy_gradient(law, device):
    for strain in STRAINS:
        body = spring_body(law, strain, device)
        x = body.positions.numpy().astype(np.float64)
        f = spring_forces(body, x)
        # h = 1e-5 m (0.1% of L0): truncation ~(h/L)^2 ~ 1e-6; float32 energy rounding
        # over 2h gives ~1e-4 of |f|. Measured worst 1.4e-4 of max |f| (linear, 0.4).
        g = fd_gradient(lambda y: spring_energy(body, y), x, 1e-5)
        np.testing.assert_allclose(f, -g, atol=5e-4 * np.abs(f).max(), err_msg=f"{law} at strain {strain}")


def fd_jacobian_check(sim, body, p, eps, what):
    """(J p from ``jacobian_products``, central difference of the forces along p)."""
    kx, cv = sim.jacobian_products(p)
    arr = body.positions if what == "x" else body.velocities
    base = arr.numpy().astype(np.float64)

    def force(sign):
        arr.assign((base + sign * eps * p).astype(np.float32))
        return sim.global_forces()

    fd = (force(1.0) - force(-1.0)) / (2 * eps)
    arr.assign(base.astype(np.float32))
    return (kx if what == "x" else cv), fd


@pytest.mark.parametrize("law", LAWS)
def test_spring_jacobian_is_the_force_derivative(law, device):
    rng = np.random.default_rng(4)
    for strain in STRAINS:
        body = spring_body(law, strain, device, damping=0.3, seed=1)
        p = rng.normal(size=(2, 3))
        sim = ImplicitSimulator([body], dt=1e-3, gravity=(0, 0, 0), psd=False)
        # At rest velocity the damping force's position derivative c (dL/dt) dn/dx is 0,
        # so df/dx is the elastic tangent alone; eps = 1e-6 m against |x| ~ 0.03 m
        # (float32 ulp 2e-9): measured worst error 9.5e-4 of max |J p| (bilinear, -0.3).
        jp, fd = fd_jacobian_check(sim, body, p, 1e-6, "x")
        np.testing.assert_allclose(jp, fd, atol=3e-3 * np.abs(jp).max(), err_msg=f"{law} at {strain}")
        # Damping is linear in v, so a large step is exact; the float32 elastic force
        # under it rounds at ~3e-8 N (measured 4.4e-7 of max |C p|).
        cv, fdv = fd_jacobian_check(sim, body, p, 1.0, "v")
        np.testing.assert_allclose(cv, fdv, atol=1e-5 * np.abs(cv).max())
        if strain < 0.0:
            # Positive control: psd clamps a compressed spring's negative T/L, its whole
            # response to a push across it, and the same comparison sees that.
            x = body.positions.numpy().astype(np.float64)
            n = (x[1] - x[0]) / np.linalg.norm(x[1] - x[0])
            across = p - (p @ n)[:, None] * n
            jp, fd = fd_jacobian_check(sim, body, across, 1e-6, "x")
            np.testing.assert_allclose(jp, fd, atol=3e-3 * np.abs(jp).max())
            clamped = ImplicitSimulator([body], dt=1e-3, gravity=(0, 0, 0), psd=True)
            jc, _ = fd_jacobian_check(clamped, body, across, 1e-6, "x")
            assert np.abs(jc).max() < 1e-4 * np.abs(fd).max() < np.abs(jc - fd).max()


# -- cell volume terms ----------------------------------------------------------------------
CELL_K = 3.0e4  # [Pa]


def random_hexahedron(rng, h=0.01):
    """8 bit-ordered corners [m] of a unit cube of edge h, each moved by ~15% of h,
    away from the origin."""
    unit = np.array([[b & 1, b >> 1 & 1, b >> 2 & 1] for b in range(8)], dtype=float)
    return h * (unit + 0.15 * rng.normal(size=(8, 3))) + np.array([0.03, -0.02, 0.05])


def numpy_kuhn_volume(x):
    """float64 volume [m^3] of one cell from the six tetrahedra of its 0-7 split."""
    v = 0.0
    for a, b, c, d in ((0, 1, 3, 7), (0, 1, 7, 5), (0, 2, 7, 3), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 7, 6)):
        v += np.dot(x[b] - x[a], np.cross(x[c] - x[a], x[d] - x[a])) / 6.0
    return v


class OneCell:
    """A single cell's volume term on the device: force, energy and Jacobian kernels."""

    def __init__(self, x, rest_volume, device):
        self.device = device
        self.cells = ck.Cells()
        self.cells.corners = wp.array(np.arange(8, dtype=np.int32).reshape(1, 8), dtype=wp.int32, device=device)
        self.cells.rest_volume = wp.array([rest_volume], dtype=float, device=device)
        self.cells.modulus = wp.array([CELL_K], dtype=float, device=device)
        self.x = wp.array(x.astype(np.float32), dtype=wp.vec3, device=device)

    def set(self, x):
        self.x.assign(x.astype(np.float32))

    def forces(self, x):
        self.set(x)
        f = wp.zeros(8, dtype=wp.vec3, device=self.device)
        wp.launch(ck.accumulate_cell_volume_forces, dim=1, inputs=[self.cells, self.x], outputs=[f], device=self.device)
        return f.numpy().astype(np.float64)

    def energy(self, x):
        self.set(x)
        e = wp.zeros(1, dtype=float, device=self.device)
        wp.launch(ck.cell_energies, dim=1, inputs=[self.cells, self.x], outputs=[e], device=self.device)
        return float(e.numpy()[0])

    def jacobian(self, x, psd):
        """(grad (8, 3), kv, kp, the product -J p as a function of p)."""
        self.set(x)
        d = self.device
        grad = wp.zeros((1, 8), dtype=wp.vec3, device=d)
        kv, kp = wp.zeros(1, dtype=float, device=d), wp.zeros(1, dtype=float, device=d)
        pdiag = wp.zeros(8, dtype=wp.mat33, device=d)
        c = self.cells
        wp.launch(ik.cell_jacobians, dim=1, inputs=[c.corners, c.rest_volume, c.modulus, self.x, psd, 1.0, grad,
                                                     kv, kp, pdiag], device=d)

        def product(p):
            y = wp.zeros(8, dtype=wp.vec3, device=d)
            pw = wp.array(p.astype(np.float32), dtype=wp.vec3, device=d)
            wp.launch(ik.cell_product, dim=1, inputs=[c.corners, grad, kv, kp, self.x, pw, 1.0, y], device=d)
            return y.numpy().astype(np.float64)

        return grad.numpy()[0].astype(np.float64), float(kv.numpy()[0]), float(kp.numpy()[0]), product


def test_volume_gradient_matches_numpy_and_sums_to_zero(device):
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = random_hexahedron(rng)
        v = numpy_kuhn_volume(x)
        rest = 0.9 * v  # strained, so the force is not zero
        cell = OneCell(x, rest, device)
        grad, kv, kp, _ = cell.jacobian(x, psd=0)
        # Reference 1: central differences of the float64 numpy volume (a quadratic in
        # each coordinate pair: exact up to rounding, ~1e-12 here).
        fd = fd_gradient(numpy_kuhn_volume, x, 1e-6)
        # Reference 2: the host's float64 twin (body.py), the stability check's input.
        host = kuhn_volume_gradients(x, np.arange(8)[None])[0]
        np.testing.assert_allclose(host, fd, atol=1e-9 * np.abs(fd).max())
        # float32 kernel against float64: measured 2.4e-7 of max |g|; 2e-6 allows the
        # cancellation in 18 cross products of 15%-perturbed edges.
        np.testing.assert_allclose(grad, fd, atol=2e-6 * np.abs(fd).max())
        # A translation keeps the volume: the 8 gradients sum to zero (measured 9.4e-8
        # of max |g|, float32 rounding of the summed corner 0).
        assert np.abs(grad.sum(axis=0)).max() < 1e-6 * np.abs(grad).max()
        # The volume the rule sees, from kp = K (V/V0 - 1): float32 (measured 3.7e-7).
        assert rest * (1.0 + kp / CELL_K) == pytest.approx(v, rel=1e-5)
        assert kv == pytest.approx(CELL_K / rest, rel=1e-6)
        # The force kernel applies -K (V/V0 - 1) dV/dx with the same gradient
        # (measured 2.5e-7 of max |f|).
        f = cell.forces(x)
        np.testing.assert_allclose(f, -kp * fd, atol=2e-6 * np.abs(kp * fd).max())


def test_cell_force_is_minus_the_energy_gradient(device):
    rng = np.random.default_rng(8)
    for compression in (0.85, 1.0, 1.2):
        x = random_hexahedron(rng)
        cell = OneCell(x, numpy_kuhn_volume(x) / compression, device)
        f = cell.forces(x)
        # h = 1e-5 m (0.1% of the edge): U is a polynomial of degree 6, truncation
        # ~(h/h_cell)^2 ~ 1e-6; float32 V/V0 rounding (1e-7) over 2h dominates, measured
        # worst 2.1e-4 of max |f| (V = V0 itself: |f| is that rounding alone, so not there).
        g = fd_gradient(cell.energy, x, 1e-5)
        if compression == 1.0:
            # V = V0: only rounding is left (measured 0.5% of this bound).
            assert np.abs(f).max() < 1e-5 * CELL_K * 0.01**2
            continue
        np.testing.assert_allclose(f, -g, atol=3e-3 * np.abs(f).max(), err_msg=f"V0 = V / {compression}")


def test_cell_jacobian_is_the_force_derivative(device):
    rng = np.random.default_rng(9)
    for compression in (0.8, 1.25):
        x = random_hexahedron(rng)
        cell = OneCell(x, numpy_kuhn_volume(x) / compression, device)
        p = rng.normal(size=(8, 3))
        eps = 1e-6  # [m], 1e-4 of the edge
        fd = (cell.forces(x + eps * p) - cell.forces(x - eps * p)) / (2 * eps)
        _, _, _, exact = cell.jacobian(x, psd=0)
        jp = -exact(p)
        # Measured worst 8.7e-4 of max |J p| (float32 forces differenced over 2 eps).
        np.testing.assert_allclose(jp, fd, atol=3e-3 * np.abs(fd).max())
        # Positive control: psd drops K (V/V0 - 1) d2V/dx2, 24-31% of the force's
        # derivative at these strains, and the comparison sees it.
        _, _, _, clamped = cell.jacobian(x, psd=1)
        assert np.abs(-clamped(p) - fd).max() > 0.05 * np.abs(fd).max()


# -- fill pressure -----------------------------------------------------------------------------
FILL_K = 1.0e4  # [Pa]


def expander(device):
    body = lattice.ellipsoid((0.04, 0.04, 0.02), 0.005, Material(youngs_modulus=2e5, density=1100.0),
                             shell_layers=1, shell_thickness=0.004, device=device, name="expander")
    return body, lattice.cavity_triangles(body)


def fill_state(body, drv, x):
    """(forces [N], pressure [Pa], energy [J]) of the fill at positions x."""
    body.positions.assign(x.astype(np.float32))
    body.forces.zero_()
    drv.add_forces()
    e = wp.zeros(1, dtype=float, device=body.device)
    wp.launch(pk.fill_energy, dim=1, inputs=[drv.volume_array, drv.schedule.volume(0.0), drv.bulk_modulus], outputs=[e],
              device=body.device)
    return body.forces.numpy().astype(np.float64), drv.pressure, float(e.numpy()[0])


def fill_gradient(body, tris, x):
    body.positions.assign(x.astype(np.float32))
    g = wp.zeros(body.num_vertices, dtype=wp.vec3, device=body.device)
    wp.launch(ik.volume_gradient, dim=tris.shape[0], inputs=[body.positions, tris, 0, g], device=body.device)
    return g.numpy().astype(np.float64)


def test_fill_force_is_minus_the_energy_gradient(device):
    body, tris = expander(device)
    x = body.positions.numpy().astype(np.float64)
    v = signed_volume(x, tris)
    target = 1.3 * v
    drv = InflationDriver(body, tris, FillSchedule([0.0], [target]), bulk_modulus=FILL_K)
    f, p, u = fill_state(body, drv, x)
    # Energy and pressure are the closed forms at the kernel's own volume (float32,
    # measured 2.4e-7); that volume is the float64 one to 1.8e-6 (float32 sums).
    vk = drv.volume
    assert vk == pytest.approx(v, rel=1e-5)
    assert u == pytest.approx(FILL_K * (target - vk) ** 2 / (2 * target), rel=1e-5)
    assert p == pytest.approx(FILL_K * (target - vk) / target, rel=1e-5)
    # dU/dx at sampled vertices: float64 differences of the volume (exact to ~1e-12)
    # times the kernels' dU/dV, itself from differences of the energy kernel at
    # V -+ 1e-3 V (U is quadratic in V: exact up to float32, measured 4e-5).
    dv = 1e-3 * v
    energy_at = lambda vol: float(_fill_energy(vol, target, device))  # noqa: E731
    du_dv = (energy_at(v + dv) - energy_at(v - dv)) / (2 * dv)
    assert du_dv == pytest.approx(-p, rel=1e-3)
    cavity = np.unique(tris)
    rng = np.random.default_rng(3)
    for i in rng.choice(cavity, size=20, replace=False):
        grad_v = fd_gradient(lambda xi: signed_volume(np.vstack([x[:i], xi[None], x[i + 1:]]), tris), x[i], 1e-6)
        # The float32 force against the float64 reference: measured 4.1e-5 of max |f|.
        np.testing.assert_allclose(f[i], -du_dv * grad_v, atol=1e-4 * np.abs(f).max(), err_msg=f"vertex {i}")
    # Above the target the fluid does not suck: no pressure, force or energy.
    drv.schedule = FillSchedule([0.0], [0.9 * v])
    f_slack, p_slack, u_slack = fill_state(body, drv, x)
    assert p_slack == 0.0 and u_slack == 0.0 and not np.any(f_slack)


def _fill_energy(volume, target, device):
    vol = wp.array([volume], dtype=float, device=device)
    e = wp.zeros(1, dtype=float, device=device)
    wp.launch(pk.fill_energy, dim=1, inputs=[vol, target, FILL_K], outputs=[e], device=device)
    return e.numpy()[0]


def test_fill_jacobian_is_the_force_derivative(device):
    """The fill force p(V) g(x) has df/dx = -(K/V_t) g g^T + p dg/dx; the implicit
    integrator keeps the first (``pressure_stiffness`` and ``pressure_product``) and
    drops the second, so the product must equal the force's central difference minus
    p times the volume gradient's central difference."""
    body, tris = expander(device)
    x = body.positions.numpy().astype(np.float64)
    v = signed_volume(x, tris)
    target = 1.01 * v  # [m^3], p = 99 Pa
    drv = InflationDriver(body, tris, FillSchedule([0.0], [target]), bulk_modulus=FILL_K)
    f, p, _ = fill_state(body, drv, x)
    g = fill_gradient(body, tris, x)
    # The implicit gradient is the force kernel's: f = p g (measured 1.4e-7 of max |f|).
    np.testing.assert_allclose(f, p * g, atol=1e-6 * np.abs(f).max())
    d = body.device
    coefficient = wp.zeros(1, dtype=float, device=d)
    wp.launch(ik.pressure_stiffness, dim=1, inputs=[drv.volume_array, target, FILL_K, 0, coefficient], device=d)
    assert coefficient.numpy()[0] == pytest.approx(FILL_K / target, rel=1e-6)
    rng = np.random.default_rng(5)
    q = rng.normal(size=x.shape)
    gw = wp.array(g.astype(np.float32), dtype=wp.vec3, device=d)
    qw = wp.array(q.astype(np.float32), dtype=wp.vec3, device=d)
    dot = wp.zeros(1, dtype=float, device=d)
    y = wp.zeros(len(x), dtype=wp.vec3, device=d)
    wp.launch(ik.volume_dot, dim=len(x), inputs=[gw, qw, 0, dot], device=d)
    wp.launch(ik.pressure_product, dim=len(x), inputs=[gw, dot, coefficient, 1.0, 0, y], device=d)
    jq = -y.numpy().astype(np.float64)
    eps = 2e-5  # [m], 0.4% of the spacing
    f_plus, p_plus, _ = fill_state(body, drv, x + eps * q)
    f_minus, p_minus, _ = fill_state(body, drv, x - eps * q)
    dg = (fill_gradient(body, tris, x + eps * q) - fill_gradient(body, tris, x - eps * q)) / (2 * eps)
    fd = (f_plus - f_minus) / (2 * eps) - p * dg
    # Measured 2.4e-3 of max |J q|: float32 rounding of V in p, differenced over 2 eps.
    np.testing.assert_allclose(jq, fd, atol=2e-2 * np.abs(jq).max())
    # Positive control: the dropped p dg/dx q (2.7 times J q at this fill) is really in
    # the force, and the comparison without its correction fails.
    assert np.abs((f_plus - f_minus) / (2 * eps) - jq).max() > 0.5 * np.abs(jq).max()
