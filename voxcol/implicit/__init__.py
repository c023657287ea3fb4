"""Linearly implicit backward Euler: large stable time steps (Baraff & Witkin 1998).

One Newton step of backward Euler per time step h. With f0 the force at the start
of the step (springs, contacts, walls, fill pressure, gravity, global damping),
K = -df/dx and C = -df/dv (both positive semi-definite, see below):

    (M (1 + h beta) + h C + h^2 K) dv = h (f0 - beta M v0) - h^2 K v0,
    v1 = v0 + dv,   x1 = x0 + h v1,

solved matrix-free by conjugate gradients with a two-level preconditioner, block
Jacobi plus a coarse solve over aggregates' translations (kernels in
``voxcol.kernels.implicit`` and ``voxcol.kernels.coarse``). The package:

* ``operator.Operator``: the matrix, from every force term's Jacobian (``voxcol.terms``),
  and its threaded product;
* ``coarse.TwoLevel``: the preconditioner's coarse level;
* ``pcg.PCG``: conjugate gradients with a named workspace;
* ``newton.Newton``: Newton iterations on the incremental potential with a
  backtracking Armijo line search on every term's energy (the load step's solve,
  and the time step's when ``newton_iterations`` > 1);
* ``quasi_static.QuasiStatic``: the equilibrium load step;
* ``simulator.ImplicitSimulator``: the time step, built from those.

What goes into K and C (each term's ``assemble``):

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
  ``body.cells``; ``voxcol.terms.CellVolumeTerm``): the PSD part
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

from .coarse import TwoLevel
from .operator import Operator
from .pcg import PCG, SOLVERS, Workspace
from .simulator import ImplicitSimulator

__all__ = ["ImplicitSimulator", "Operator", "PCG", "SOLVERS", "TwoLevel", "Workspace"]
