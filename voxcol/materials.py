"""Materials in physical terms and the rule that turns them into springs and masses.

The rule (per hexahedral cell, then summed over the cells that share a link)
-----------------------------------------------------------------------------
A body is a mesh of hexahedral cells. Each cell of Young's modulus E [Pa] contributes
a spring along each of its 12 edges, 12 face diagonals and, in the default
26-neighbourhood, 4 body diagonals, with stiffness

    k = c_class * E * h_eq,      h_eq = L0 / sqrt(class)      [N/m]

where ``class`` is 1 (edge), 2 (face diagonal) or 3 (body diagonal) and h_eq is the
cell size that link implies. A link shared by several cells (an interior edge by 4,
an interior face diagonal by 2) sums their contributions, so a cell on the body's
boundary carries exactly the stiffness of one interior cell: the lattice's energy
is a sum of identical cell energies and the boundary is not over-stiff.

The coefficients make the infinite cubic lattice elastically isotropic and give it
the input Young's modulus exactly at small strain. For central springs of bulk
stiffness k1 (axis), k2 (face diagonal), k3 (body diagonal) on a cubic lattice of
spacing h, the elastic constants are

    C11 = (k1 + 2*k2 + 4/3*k3) / h,   C12 = C44 = (k2 + 4/3*k3) / h.

Isotropy (C11 - C12 = 2*C44) asks k1 = k2 + 8/3*k3. Taking k2 = k3 = kappa gives
k1 = 11/3*kappa and E = 35/6 * kappa / h, so kappa = 6/35 * E * h; per cell the
edge takes k1/4 (an edge has 4 cells), the face diagonal k2/2, the body diagonal k3.
In the 18-neighbourhood (no body diagonals) isotropy asks k1 = k2 = 0.4 * E * h.

Every central-spring lattice obeys the Cauchy relation C12 = C44, which pins its
Poisson ratio at nu = C12 / (C11 + C12) = 1/4 — soft tissue's 0.45-0.5 is out of
reach of this model; ``EFFECTIVE_POISSON_RATIO`` is what the lattice gives, and the
stretch test in the tests measures it.

Poisson ratio above 1/4: a material may ask for nu in [1/4, 1/2). Each cell then also
gets a volumetric modulus K_v [Pa] (``voxcol.kernels.cells``: energy K_v V0 (dV/V0)^2 / 2,
which adds K_v to the bulk modulus), and its springs are scaled so the pair still has
the input E:

    mu = E / (2 (1 + nu)),   springs for E_s = mu / 0.4 (a spring lattice has mu = 0.4 E_s),
    K_v = E / (3 (1 - 2 nu)) - E_s / 1.5 (a spring lattice has bulk modulus E_s / 1.5).

At nu = 1/4 this is the plain spring lattice (K_v = 0). The volume term also keeps
cells from folding inside out under deep compression, which a central-spring lattice
allows and then keeps as a stable, permanent dent.

Damping along a link follows the same rule with the viscosity eta [Pa*s] in place of
E (a Kelvin-Voigt solid): c = c_class * eta * h_eq [N*s/m].

Mass: each cell's mass rho * V_cell [kg] goes in equal eighths to its 8 corners,
so the body's mass is rho times its meshed volume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import _checks
from .kernels.types import SpringLaw

# Per-cell share of the bulk stiffness, by link class (1 edge, 2 face diag, 3 body diag).
CELL_COEFFICIENTS = {
    26: {1: (11.0 / 3.0) * (6.0 / 35.0) / 4.0, 2: (6.0 / 35.0) / 2.0, 3: 6.0 / 35.0},
    18: {1: 0.4 / 4.0, 2: 0.4 / 2.0},
}
DEFAULT_NEIGHBOURHOOD = 26
EFFECTIVE_POISSON_RATIO = 0.25

LAWS = tuple(law.name.lower() for law in SpringLaw)  # the ``law`` keys, in id order


@dataclass(frozen=True)
class Material:
    """A soft or stiff solid, in physical terms.

    youngs_modulus: small-strain Young's modulus E [Pa]
    density: mass density rho [kg/m^3]
    viscosity: Kelvin-Voigt viscosity eta [Pa*s], damping along each spring
    law: "linear", "cubic", "exponential" or "bilinear" (see ``voxcol.kernels.springs``)
    cubic_coefficient: k3/k1 of the cubic law [-]
    exponential_rate: b of the exponential law [-]
    knee_strain: strain where the bilinear law changes slope [-]
    knee_stiffness_ratio: slope above the knee over the slope below it, bilinear [-]
    strain_limit: the largest |strain| a spring of this material is expected to
        reach in a run [-]; the stability check takes the tangent stiffness there
    poisson_ratio: nu in [0.25, 0.5) [-]; above 0.25 a cell volume term is added
        (see the module docstring)
    """

    name: str = "material"
    youngs_modulus: float = 3.0e3
    density: float = 1000.0
    viscosity: float = 0.0
    law: str = "linear"
    cubic_coefficient: float = 0.0
    exponential_rate: float = 1.0
    knee_strain: float = 0.1
    knee_stiffness_ratio: float = 1.0
    strain_limit: float = 0.5
    poisson_ratio: float = EFFECTIVE_POISSON_RATIO

    def __post_init__(self):
        p = f"material {self.name!r}: "
        _checks.positive(p + "youngs_modulus", self.youngs_modulus)
        _checks.positive(p + "density", self.density)
        _checks.non_negative(p + "viscosity", self.viscosity)
        if self.law not in LAWS:
            raise ValueError(f"{p}law must be one of {', '.join(LAWS)}, got {self.law!r}")
        _checks.non_negative(p + "cubic_coefficient", self.cubic_coefficient)
        _checks.positive(p + "exponential_rate", self.exponential_rate)
        _checks.positive(p + "knee_strain", self.knee_strain)
        _checks.positive(p + "knee_stiffness_ratio", self.knee_stiffness_ratio)
        _checks.positive(p + "strain_limit", self.strain_limit)
        _checks.finite(p + "poisson_ratio", self.poisson_ratio)
        if not EFFECTIVE_POISSON_RATIO <= self.poisson_ratio < 0.5:
            raise ValueError(f"{p}poisson_ratio must be in [0.25, 0.5) (a spring lattice gives 0.25, the volume "
                             f"term raises it), got {self.poisson_ratio!r}")
        if self.strain_limit >= 1.0:
            raise ValueError(f"{p}strain_limit must be below 1 (a spring cannot shrink to nothing), got {self.strain_limit!r}")

    @property
    def spring_youngs_modulus(self) -> float:
        """E_s [Pa] the springs are built for, so that springs and volume term give E."""
        return self.youngs_modulus / (0.8 * (1.0 + self.poisson_ratio))

    @property
    def volume_modulus(self) -> float:
        """K_v [Pa] of the cell volume term (0 at nu = 1/4)."""
        k = self.youngs_modulus / (3.0 * (1.0 - 2.0 * self.poisson_ratio)) - self.spring_youngs_modulus / 1.5
        return max(0.0, k)

    @property
    def law_id(self) -> SpringLaw:
        """The kernels' id of ``law``."""
        return SpringLaw[self.law.upper()]

    @property
    def law_params(self) -> tuple[float, float]:
        """(p0, p1) as the kernels read them."""
        if self.law == "cubic":
            return (self.cubic_coefficient, 0.0)
        if self.law == "exponential":
            return (self.exponential_rate, 0.0)
        if self.law == "bilinear":
            return (self.knee_strain, self.knee_stiffness_ratio)
        return (0.0, 0.0)

    def max_tangent_factor(self) -> float:
        """max g'(eps) over |eps| <= strain_limit: the tangent over the small-strain k."""
        e = self.strain_limit
        if self.law == "cubic":
            return 1.0 + 3.0 * self.cubic_coefficient * e * e
        if self.law == "exponential":
            return math.exp(self.exponential_rate * e)
        if self.law == "bilinear":
            return max(1.0, self.knee_stiffness_ratio) if e > self.knee_strain else 1.0
        return 1.0


# Literature values for the bundled scenes (see the scene files for the sources).
BREAST_FAT = Material("breast_fat", youngs_modulus=3.25e3, density=1000.0, viscosity=5.0)
SKIN = Material("skin", youngs_modulus=50.0e3, density=1000.0, viscosity=20.0)
