"""warp-sdf: manipulation planning with learned functionals of signed-distance fields.

Public API (see docs/architecture.md)::

    import warp_sdf as ws
    grid = ws.Grid(lo=(-0.35, -0.35), hi=(0.35, 0.35), shape=(140, 140))
    phi = ws.sdf_box(grid, half_extents=(0.05, 0.03))
    phiq = ws.transform(phi, grid, q)
    ws.collision(phi1, phi2, grid, sharpness=a, q1=None, q2=None)
"""

from warp_sdf.grid import Grid

__all__ = ["Grid"]
__version__ = "0.1.0"
