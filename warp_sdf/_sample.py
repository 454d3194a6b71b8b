"""``sample``: an SDF evaluated at arbitrary points (internal; public through :mod:`warp_sdf.ops`)."""

from __future__ import annotations

import torch

from warp_sdf import _warp
from warp_sdf._inputs import (
    broadcast_batches,
    check_grid,
    check_same_device,
    check_sdf,
    check_tensor,
    internal_layout,
    leading_shape,
    rows_and_index,
)
from warp_sdf.grid import Grid

__all__ = ["sample", "resample"]


class _Sample(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rows, idx, points3, dims, geo):
        wp = _warp.wp()
        K = _warp.kernels()
        B, M = points3.shape[0], points3.shape[1]
        out = torch.empty((B, M, 4), device=rows.device, dtype=rows.dtype)
        if B * M > 0:
            _warp.launch(
                K.sample_sdf_kernel,
                (B, M),
                [_warp.arr(rows), _warp.arr(idx), _warp.arr(points3), geo, wp.vec3i(*dims), _warp.arr(out)],
                rows.device,
            )
        ctx.save_for_backward(rows, idx, points3, out)
        ctx.dims, ctx.geo = dims, geo
        return out[..., 0]

    @staticmethod
    def backward(ctx, grad_value):
        rows, idx, points3, out = ctx.saved_tensors
        grad_rows = None
        if ctx.needs_input_grad[0]:
            # Scatter through the same integration machinery would be overkill for a
            # few points: do it with torch on the interpolation weights.
            grad_rows = _scatter_points(rows, idx, points3, grad_value, ctx.dims, ctx.geo)
        grad_points = None
        if ctx.needs_input_grad[2]:
            grad_points = grad_value[..., None] * out[..., 1:4]
        return grad_rows, None, grad_points, None, None


def _scatter_points(rows, idx, points3, grad_value, dims, geo_arr):
    """d(sum grad_value * phi(points))/d(phi rows), the adjoint of interpolation (torch, small M)."""
    geo = _warp.geo_values(geo_arr)
    lo = torch.tensor(geo[:3], dtype=rows.dtype, device=rows.device)
    h = torch.tensor(geo[3:], dtype=rows.dtype, device=rows.device)
    n = torch.tensor(dims, device=rows.device)
    hi = lo + h * (n - 1).to(rows.dtype)
    c = torch.minimum(torch.maximum(points3, lo), hi)
    u = (c - lo) / h
    i0 = torch.minimum(torch.clamp(torch.floor(u).long(), min=0), torch.clamp(n - 2, min=0))
    f = u - i0.to(u.dtype)
    grad_rows = torch.zeros_like(rows)
    degenerate0 = dims[0] == 1
    for corner in range(8):
        o = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
        if degenerate0 and o[0]:
            continue
        w = grad_value.clone()
        ii = []
        for d in range(3):
            if d == 0 and degenerate0:
                ii.append(torch.zeros_like(i0[..., 0]))
                continue
            w = w * (f[..., d] if o[d] else 1 - f[..., d])
            ii.append(i0[..., d] + o[d])
        flat = (ii[0] * dims[1] + ii[1]) * dims[2] + ii[2]
        row = idx.long()[:, None].expand_as(flat)
        grad_rows.index_put_((row.reshape(-1), flat.reshape(-1)), w.reshape(-1), accumulate=True)
    return grad_rows


def sample(phi: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Evaluate an SDF at arbitrary body-frame points (interpolated, with the out-of-grid extension).

    Backward: the gradient to the points is the SDF gradient saved by the forward
    Warp launch (fused value + gradient); the gradient to ``phi`` scatters through
    the interpolation weights. Differentiable in ``phi`` and ``points``.

    Args:
        phi: ``(*Bphi, *grid.shape)`` [m].
        points: ``(*Bp, M, grid.dim)`` points in the SDF's frame [m].
    Returns:
        ``(*broadcast(Bphi, Bp), M)`` values [m].
    """
    check_grid(grid)
    check_sdf(grid, phi, "phi")
    check_tensor(points, "points")
    check_same_device(phi=phi, points=points)
    if points.dim() < 2 or points.shape[-1] != grid.dim:
        raise ValueError(f"points must have shape (..., M, {grid.dim}), got {tuple(points.shape)}")
    batch = broadcast_batches(phi=leading_shape(phi, grid.dim), points=leading_shape(points, 2))
    rows, idx = rows_and_index(phi, grid, batch)
    M = points.shape[-2]
    pts = points.to(phi.dtype).expand(*batch, M, grid.dim).reshape(-1, M, grid.dim)
    if grid.dim == 2:
        pts = torch.cat([torch.zeros_like(pts[..., :1]), pts], dim=-1)
    dims, geo = internal_layout(grid)
    out = _Sample.apply(rows.contiguous(), idx, pts.contiguous(), dims, _warp.geo_array(geo, phi))
    return out.reshape(*batch, M)


def resample(phi: torch.Tensor, grid: Grid, target: Grid) -> torch.Tensor:
    """The SDFs ``phi`` (on ``grid``) at the nodes of ``target``: :func:`sample` at its nodes.

    The one way a body-frame SDF moves to another grid (a model's coarser grid, say), used
    alike by training and planning so that both see the same field. ``phi`` itself when the
    grids are equal.

    Args:
        phi: ``(*B, *grid.shape)`` [m].
        grid, target: grids of the same dimension.
    Returns:
        ``(*B, *target.shape)`` [m].
    """
    if target == grid:
        return phi
    if target.dim != grid.dim:
        raise ValueError(f"cannot resample a {grid.dim}D SDF onto a {target.dim}D grid")
    pts = target.points(device=phi.device, dtype=phi.dtype).reshape(-1, grid.dim)
    batch = phi.shape[: phi.dim() - grid.dim]
    return sample(phi, grid, pts).reshape(*batch, *target.shape)
