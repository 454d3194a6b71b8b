"""Regular 2D / 3D grids X_h on which SDFs are sampled.

Convention (used by every kernel, reference and model in warp-sdf): grids are
**node-centred**. Along axis ``d`` the grid has ``shape[d]`` nodes, the first at
``lo[d]`` and the last at ``hi[d]``::

    x_i = lo + i * spacing,   spacing = (hi - lo) / (shape - 1),   i = 0 .. shape-1

An SDF on the grid is a tensor whose trailing dimensions equal ``grid.shape``,
indexed ``phi[..., i, j(, k)]`` with ``i`` along x, ``j`` along y, ``k`` along z
(``indexing="ij"``; the last axis is the fastest in memory). Between nodes an
SDF is interpolated (bi/tri)linearly; outside ``[lo, hi]`` it is extended as
``phi(clamp(p)) + |p - clamp(p)|``. Integrals over X are sums over the nodes
times :attr:`Grid.cell_volume` (the trapezoidal weights at the border are not
used: the objects of interest lie inside the grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

__all__ = ["Grid"]


@dataclass(frozen=True)
class Grid:
    """A node-centred regular grid over the box ``[lo, hi]`` in 2D or 3D.

    Args:
        lo: lower corner [m], length 2 or 3.
        hi: upper corner [m], same length, strictly above ``lo``.
        shape: node count per axis, each >= 2.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]

    def __init__(self, lo: Sequence[float], hi: Sequence[float], shape: Sequence[int]):
        lo_t = tuple(float(v) for v in lo)
        hi_t = tuple(float(v) for v in hi)
        try:
            shape_t = tuple(int(v) for v in shape)
        except TypeError:
            raise TypeError(f"shape must be a sequence of ints, got {shape!r}") from None
        if len(lo_t) not in (2, 3):
            raise ValueError(f"lo must have 2 or 3 entries (2D or 3D grid), got {len(lo_t)}")
        if len(hi_t) != len(lo_t) or len(shape_t) != len(lo_t):
            raise ValueError(
                f"lo, hi and shape must have the same length, got {len(lo_t)}, {len(hi_t)}, {len(shape_t)}"
            )
        if not all(math.isfinite(v) for v in lo_t + hi_t):
            raise ValueError(f"lo and hi must be finite, got lo={lo_t}, hi={hi_t}")
        if any(h <= l for l, h in zip(lo_t, hi_t)):
            raise ValueError(f"hi must be strictly above lo on every axis, got lo={lo_t}, hi={hi_t}")
        if any(n < 2 for n in shape_t):
            raise ValueError(f"shape needs at least 2 nodes per axis, got {shape_t}")
        object.__setattr__(self, "lo", lo_t)
        object.__setattr__(self, "hi", hi_t)
        object.__setattr__(self, "shape", shape_t)

    # ------------------------------------------------------------------ geometry
    @property
    def dim(self) -> int:
        """2 or 3."""
        return len(self.shape)

    @property
    def spacing(self) -> tuple[float, ...]:
        """Node spacing per axis [m]."""
        return tuple((h - l) / (n - 1) for l, h, n in zip(self.lo, self.hi, self.shape))

    @property
    def cell_volume(self) -> float:
        """Volume (3D, [m^3]) or area (2D, [m^2]) that each node stands for in an integral."""
        return math.prod(self.spacing)

    @property
    def node_count(self) -> int:
        return math.prod(self.shape)

    def axes(self, device=None, dtype=torch.float32) -> list[torch.Tensor]:
        """Node coordinates per axis [m], each of shape ``(shape[d],)``."""
        return [
            torch.linspace(l, h, n, device=device, dtype=dtype) for l, h, n in zip(self.lo, self.hi, self.shape)
        ]

    def points(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """World coordinates of the nodes, shape ``(*grid.shape, dim)`` [m]."""
        return torch.stack(torch.meshgrid(*self.axes(device, dtype), indexing="ij"), dim=-1)

    def world_to_index(self, points_world: torch.Tensor) -> torch.Tensor:
        """Continuous (fractional) node index of world points; node i sits at index i.

        Args:
            points_world: ``(..., dim)`` [m].
        Returns:
            ``(..., dim)`` float index, not clamped.
        """
        self._check_points(points_world, "points_world")
        lo = torch.tensor(self.lo, device=points_world.device, dtype=points_world.dtype)
        h = torch.tensor(self.spacing, device=points_world.device, dtype=points_world.dtype)
        return (points_world - lo) / h

    def index_to_world(self, index: torch.Tensor) -> torch.Tensor:
        """World coordinates [m] of (possibly fractional) node indices ``(..., dim)``."""
        self._check_points(index, "index")
        lo = torch.tensor(self.lo, device=index.device, dtype=index.dtype if index.is_floating_point() else None)
        h = torch.tensor(self.spacing, device=index.device, dtype=lo.dtype)
        return lo + index.to(lo.dtype) * h

    def nearest_index(self, points_world: torch.Tensor) -> torch.Tensor:
        """Index of the nearest node (clamped into the grid), ``(..., dim)`` int64."""
        idx = torch.round(self.world_to_index(points_world)).long()
        hi = torch.tensor(self.shape, device=idx.device) - 1
        return torch.minimum(torch.clamp(idx, min=0), hi)

    def contains(self, points_world: torch.Tensor) -> torch.Tensor:
        """Whether points lie in the closed box ``[lo, hi]``, shape ``(...)`` bool."""
        self._check_points(points_world, "points_world")
        lo = torch.tensor(self.lo, device=points_world.device, dtype=points_world.dtype)
        hi = torch.tensor(self.hi, device=points_world.device, dtype=points_world.dtype)
        return ((points_world >= lo) & (points_world <= hi)).all(dim=-1)

    # ------------------------------------------------------------------ helpers
    def pose_size(self) -> int:
        """Length of a pose vector on this grid: 3 for SE(2), 7 for SE(3)."""
        return 3 if self.dim == 2 else 7

    def check_sdf(self, phi, name: str = "phi") -> None:
        """Raise a clear error unless ``phi`` is a floating tensor whose trailing dims are ``grid.shape``."""
        if not isinstance(phi, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(phi).__name__}")
        if not phi.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {phi.dtype}")
        if tuple(phi.shape[phi.dim() - self.dim :]) != self.shape or phi.dim() < self.dim:
            raise ValueError(f"{name} has shape {tuple(phi.shape)}, but its trailing dims must be the grid shape {self.shape}")

    def _check_points(self, p, name):
        if not isinstance(p, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(p).__name__}")
        if p.shape[-1:] != (self.dim,):
            raise ValueError(f"{name} must have a last dimension of {self.dim}, got shape {tuple(p.shape)}")

    def __repr__(self) -> str:
        return f"Grid(lo={self.lo}, hi={self.hi}, shape={self.shape})"
