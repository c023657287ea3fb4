"""Integer enums shared by the host and the kernels.

Warp folds an ``IntEnum`` member read inside a kernel or ``wp.func``
(``law == SpringLaw.CUBIC``) into a compile-time integer constant, exactly as a
``wp.constant``, so the host and the kernels read one definition of each id.
A value stored in a device array (``Springs.law``) is the member's integer.
"""

from enum import IntEnum


class SpringLaw(IntEnum):
    """The tension law of a spring (see ``voxcol.kernels.springs``); the member's
    lower-case name is the material's ``law`` key."""

    LINEAR = 0
    CUBIC = 1
    EXPONENTIAL = 2
    BILINEAR = 3


class Eliminator(IntEnum):
    """How a contact's penalty force is directed (see ``voxcol.collision.eliminator``).

    LINE: along the line joining the B vertex to its A partner, k (r - d).
    PLANE3: along the normal of the plane through the three nearest A vertices,
        the reaction split over them by barycentric weights.
    NORMAL: along A's outward vertex normal, with signed depth.
    SURFACE: each surface vertex of either body against the other's closest surface
        triangle, within a contact thickness (``voxcol.collision.surface``).
    """

    LINE = 0
    PLANE3 = 1
    NORMAL = 2
    SURFACE = 3
