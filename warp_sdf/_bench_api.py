"""Internal entry points for the kernel benchmark and the performance tools (``tools/perf/``).

Not public API, and not for planners: a benchmark that times a kernel alone needs the
operands an op would launch it with, prepared once, outside the timed loop. These
functions give it exactly those (validated and laid out by the ops' own code), so that
``warp_sdf.bench_kernels``, ``tools/perf/*.py`` and the tests never reach into the ops' private
names. Changing what they return means updating those callers, nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from warp_sdf import _warp
from warp_sdf._transform import build_quads, transform_launch, transform_operands
from warp_sdf.grid import Grid

__all__ = ["TransformCase", "pose_kernel_launcher", "transform_case"]


@dataclass(frozen=True)
class TransformCase:
    """The operands of one dense ``transform`` launch, as ``transform`` prepares them.

    Attributes:
        rows: ``(R, N)`` contiguous SDF rows.
        idx: ``(B,)`` int32 row of each batch item.
        pose: ``(B, 12)`` ``world_T_body`` rows ``[R (3x3), r]`` in the kernels' internal layout.
        geo: the grid geometry tensor (``_warp.geo_array``).
        dims: internal grid dims ``(n0, n1, n2)`` (2D: ``n0 = 1``).
        quads: corner quads ``(R, quad_count, 4)`` when ``transform`` would read them
            (large float32 batches), else None.
    """

    rows: torch.Tensor
    idx: torch.Tensor
    pose: torch.Tensor
    geo: torch.Tensor
    dims: tuple
    quads: torch.Tensor | None

    def new_out(self) -> torch.Tensor:
        """An uninitialised output ``(B, N)``."""
        return self.rows.new_empty((self.idx.shape[0], self.rows.shape[1]))

    def with_quads(self) -> TransformCase:
        """This case reading corner quads (built here if ``transform`` would not build them;
        float32 only)."""
        if self.quads is not None:
            return self
        return replace(self, quads=build_quads(self.rows, self.dims))

    def without_quads(self) -> TransformCase:
        """This case on the scalar kernel."""
        return replace(self, quads=None)

    def launch(self, out: torch.Tensor, pose: torch.Tensor | None = None, run: int | None = None) -> torch.Tensor:
        """The forward launch into ``out`` ``(B, N)`` (the quad kernel when :attr:`quads` is
        set, else the scalar one), at ``pose`` rows (default :attr:`pose`) and ``run`` nodes
        per thread (default the device's ``TRANSFORM_RUN``)."""
        return transform_launch(self.rows, self.idx, self.pose if pose is None else pose, self.geo, self.dims, out,
                                self.quads, run=run)


def transform_case(phi: torch.Tensor, grid: Grid, q: torch.Tensor) -> TransformCase:
    """The :class:`TransformCase` of ``transform(phi, grid, q)`` (its pose check done here: a
    bad pose raises as ``transform`` would). Corner quads, if ``transform`` would use them,
    are built once here."""
    _, rows, idx, _, pose, check, dims, geo, quads = transform_operands(phi, grid, q)
    check()
    return TransformCase(rows, idx, pose, geo, tuple(dims), quads)


def pose_kernel_launcher(q: torch.Tensor):
    """A function of no arguments that launches the pose kernel on SE(2) poses ``q`` ``(B, 3)``
    into buffers made here: one small Warp launch through the ops' launch path, the unit a
    call's host cost is counted in."""
    rows = torch.empty((q.shape[0], 12), device=q.device, dtype=q.dtype)
    flags = torch.zeros(2, dtype=torch.int32, device=q.device)
    K = _warp.kernels()

    def launch():
        _warp.launch(K.pose_matrix_kernel, (1, q.shape[0]), [q, q, 0, rows, rows, flags], q.device)

    return launch
