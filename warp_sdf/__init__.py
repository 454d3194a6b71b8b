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

import importlib.util as _util
import os as _os
import sys as _sys


class _CheckoutFinder:
    """``warp_sdf.kernels`` / ``.sim`` / ``.training`` of a source checkout are that checkout's
    own ``kernels/``, ``sim/``, ``training/`` (pyproject's package-dir). Without this finder an
    editable install maps them to the checkout it was made from, so a second checkout or git
    worktree running its own ``warp_sdf/`` (``python -m warp_sdf.cli`` from its root) would run
    another checkout's simulation and training code: seen here as evaluation rows of one commit
    computed partly with another's models. Installed packages (no such directories beside
    ``warp_sdf/``) are untouched."""

    root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
    dirs = {"warp_sdf.kernels": "kernels", "warp_sdf.sim": "sim", "warp_sdf.training": "training"}

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        d = cls.dirs.get(fullname)
        if d is None:
            return None
        pkg = _os.path.join(cls.root, d)
        return _util.spec_from_file_location(fullname, _os.path.join(pkg, "__init__.py"),
                                             submodule_search_locations=[pkg])

    @classmethod
    def applies(cls) -> bool:
        return _os.path.isfile(_os.path.join(cls.root, "pyproject.toml")) and all(
            _os.path.isfile(_os.path.join(cls.root, d, "__init__.py")) for d in cls.dirs.values())


if _CheckoutFinder.applies() and _CheckoutFinder not in _sys.meta_path:
    _sys.meta_path.insert(0, _CheckoutFinder)

from warp_sdf.grid import Grid  # noqa: E402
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
