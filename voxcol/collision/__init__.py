"""Collision of body pairs: a region-of-interest voxel grid per pair, penalty forces.

Architecture after the paper's figure 4: ``Collision`` is the facade over one pair;
``Initializer`` builds its ``VoxelData`` (a dense grid fixed to body A, regrown when
A leaves it); a ``CollisionDetector`` (``VoxelDetector``) finds the contacts; a
``CollisionEliminator`` ("line", "plane3", "normal": vertex rules within a radius;
"surface": vertex-triangle contact both ways within a thickness) turns them into forces.
``find_contacts`` / ``ContactFinder`` find pairs between two bare point sets by the
grid's counting sort and a two-pass exact-slot output; ``find_triangle_contacts`` /
``TriangleContactFinder`` points within a band of a triangle mesh.
"""

from .collision import Collision, GridOverflowError
from .detector import CollisionDetector, VoxelDetector
from .eliminator import (
    ELIMINATORS,
    CollisionEliminator,
    LineEliminator,
    NormalEliminator,
    Plane3Eliminator,
    make_eliminator,
)
from .find import find_contacts, find_triangle_contacts
from .finder import ContactFinder, TriangleContactFinder
from .initializer import DEFAULT_VOXEL_BUDGET, MODES, Initializer, voxel_size_for
from .surface import SurfaceEliminator
from .voxel_data import VoxelData

__all__ = [
    "Collision",
    "CollisionDetector",
    "ContactFinder",
    "CollisionEliminator",
    "DEFAULT_VOXEL_BUDGET",
    "ELIMINATORS",
    "GridOverflowError",
    "Initializer",
    "LineEliminator",
    "MODES",
    "NormalEliminator",
    "Plane3Eliminator",
    "SurfaceEliminator",
    "TriangleContactFinder",
    "VoxelData",
    "VoxelDetector",
    "find_contacts",
    "find_triangle_contacts",
    "make_eliminator",
    "voxel_size_for",
]
