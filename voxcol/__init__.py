"""voxcol: soft tissue against foreign bodies on NVIDIA Warp.

Nonlinear mass-spring lattices, a region-of-interest voxel grid per body pair for
collision detection, penalty forces for its removal, and USD frames for review.
"""

__version__ = "0.1.0"

from . import lattice  # noqa: E402
from .body import Body  # noqa: E402
from .collision import (  # noqa: E402
    Collision, ContactFinder, TriangleContactFinder, find_contacts, find_triangle_contacts,
)
from .drivers import FillSchedule, InflationDriver, KinematicDriver, PlaneWall, TranslationPath  # noqa: E402
from .materials import Material  # noqa: E402
from .runner import RunResult, run_scene  # noqa: E402
from .scene import Scene, load_scene  # noqa: E402
from .schema import SceneError  # noqa: E402
from .simulator import Simulator  # noqa: E402

__all__ = [
    "Body", "Collision", "ContactFinder", "FillSchedule", "InflationDriver", "KinematicDriver", "Material",
    "PlaneWall", "RunResult", "Scene", "SceneError", "Simulator", "TranslationPath", "TriangleContactFinder", "find_contacts",
    "find_triangle_contacts", "lattice", "load_scene", "run_scene",
    "__version__",
]
