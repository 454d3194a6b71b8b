"""warp-sdf: manipulation planning with learned functionals of signed-distance fields.

Public API (see docs/architecture.md)::

    import warp_sdf as ws
    grid = ws.Grid(lo=(-0.35, -0.35), hi=(0.35, 0.35), shape=(140, 140))
    phi = ws.sdf_box(grid, half_extents=(0.05, 0.03))
    phiq = ws.transform(phi, grid, q)
    ws.collision(phi1, phi2, grid, sharpness=a, q1=None, q2=None)

Importing this package loads torch and numpy only; Warp is loaded on the first
kernel launch, newton and rerun only by ``warp_sdf.sim`` / ``warp_sdf.viz``.
"""

from warp_sdf.grid import Grid
from warp_sdf.ops import collision, contact, goal, resample, sample, transform
from warp_sdf.sdf import (
    sdf_box,
    sdf_capsule,
    sdf_cylinder,
    sdf_difference,
    sdf_intersection,
    sdf_l_shape,
    sdf_mesh,
    sdf_sphere,
    sdf_torus,
    sdf_union,
)

__all__ = [
    "Grid",
    "collision",
    "contact",
    "goal",
    "resample",
    "sample",
    "sdf_box",
    "sdf_capsule",
    "sdf_cylinder",
    "sdf_difference",
    "sdf_intersection",
    "sdf_l_shape",
    "sdf_mesh",
    "sdf_sphere",
    "sdf_torus",
    "sdf_union",
    "transform",
]
__version__ = "0.1.0"
