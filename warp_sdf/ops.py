"""Differentiable SDF ops: rigid transforms and the analytic functionals (paper section 6).

Each public function validates its inputs, flattens batches to rows, and calls a
private ``torch.autograd.Function`` that launches the Warp kernels of
``warp_sdf.kernels.sdf_ops``. Poses enter the kernels as ``world_T_body``
matrices built here with plain torch ops, so the pose parameterisation (SE(2)
angle, SE(3) quaternion with its normalisation) is differentiated by torch
autograd, and the kernels only produce gradients with respect to R and r.
"""

from __future__ import annotations

import math

import torch

from warp_sdf import _warp
from warp_sdf.grid import Grid

__all__ = ["transform", "collision", "goal", "contact", "sample", "pose_matrix", "CULL_EPS"]

#: A node is skipped by the fused collision / goal kernels only when its sigmoid
#: factor is provably below this value (so is its integrand, which is a product
#: with another factor in [0, 1]). A culled sum therefore differs from the full
#: one by less than CULL_EPS * (number of nodes) * cell_volume.
CULL_EPS = 1e-9
_CULL_Z = math.log(1.0 / CULL_EPS - 1.0)  # sigmoid(-z) = CULL_EPS


# ============================================================================ validation / layout
def _check_tensor(t, name):
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")


def _check_grid(grid):
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a warp_sdf.Grid, got {type(grid).__name__}")


def _check_same_device(**tensors):
    devs = {name: t.device for name, t in tensors.items() if t is not None}
    if len(set(devs.values())) > 1:
        desc = ", ".join(f"{n} on {d}" for n, d in devs.items())
        raise ValueError(f"all tensors must be on one device, got {desc}")


def _check_pose(q, grid, name):
    _check_tensor(q, name)
    size = grid.pose_size()
    if q.dim() == 0 or q.shape[-1] != size:
        kind = "SE(2) [x, y, theta]" if grid.dim == 2 else "SE(3) [x, y, z, qx, qy, qz, qw]"
        raise ValueError(
            f"{name} must have a last dimension of {size} ({kind}) on a {grid.dim}D grid, got shape {tuple(q.shape)}"
        )
    if not bool(torch.isfinite(q.detach()).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    if grid.dim == 3:
        qn = torch.linalg.vector_norm(q.detach()[..., 3:], dim=-1)
        if bool((qn < 1e-12).any()):
            raise ValueError(f"{name} has a zero quaternion (its last four entries have norm 0)")


def _check_sharpness(sharpness, grid):
    if sharpness is None:
        return 4.0 / min(grid.spacing)
    try:
        a = float(sharpness)
    except (TypeError, ValueError):
        raise TypeError(f"sharpness must be a positive number, got {sharpness!r}") from None
    if not math.isfinite(a) or a <= 0.0:
        raise ValueError(f"sharpness must be positive and finite, got {sharpness!r}")
    return a


def _batch_shape(t, trailing):
    return tuple(t.shape[: t.dim() - trailing])


def _rows_and_index(phi, grid, batch_shape):
    """phi (*Bphi, *grid) -> rows (R, N) and, for each broadcast batch item, its row index (B,) int32."""
    bphi = _batch_shape(phi, grid.dim)
    rows = phi.reshape(-1, grid.node_count)
    idx = torch.arange(rows.shape[0], device=phi.device, dtype=torch.int32).reshape(bphi)
    idx = idx.expand(batch_shape).reshape(-1).contiguous()
    return rows, idx


def _internal(grid):
    """(dims, geo list) of the internal 3D layout (a 2D grid becomes (1, nx, ny))."""
    if grid.dim == 2:
        dims = (1, grid.shape[0], grid.shape[1])
        lo = (0.0, grid.lo[0], grid.lo[1])
        h = (1.0, grid.spacing[0], grid.spacing[1])
    else:
        dims = grid.shape
        lo = grid.lo
        h = grid.spacing
    return dims, list(lo) + list(h)


def pose_matrix(q: torch.Tensor, grid: Grid) -> torch.Tensor:
    """``world_T_body`` as 12 numbers ``[R (3x3 row-major), r (3)]`` in the internal 3D layout.

    SE(2) ``[x, y, theta]`` becomes a rotation about the (degenerate) axis 0 and a
    translation ``(0, x, y)``; SE(3) ``[x, y, z, qx, qy, qz, qw]`` normalises the
    quaternion. Plain torch ops, differentiable in q.

    Args:
        q: ``(..., 3)`` on a 2D grid or ``(..., 7)`` on a 3D grid.
    Returns:
        ``(..., 12)``.
    """
    if grid.dim == 2:
        x, y, th = q.unbind(-1)
        c, s = torch.cos(th), torch.sin(th)
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        R = [one, zero, zero, zero, c, -s, zero, s, c]
        t = [zero, x, y]
    else:
        t = list(q[..., :3].unbind(-1))
        u = q[..., 3:]
        u = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True)
        qx, qy, qz, qw = u.unbind(-1)
        R = [
            1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw),
            2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw),
            2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy),
        ]  # fmt: skip
    return torch.stack(R + t, dim=-1)


def _pose_grad(pose, sums):
    """dF/d[R, r] (B, 12) from the line sums G (B, 3), M (B, 9) of a kernel."""
    G = sums[:, 0:3]
    M = sums[:, 3:12].reshape(-1, 3, 3)
    R = pose[:, :9].reshape(-1, 3, 3)
    r = pose[:, 9:12]
    dR = M - r[:, :, None] * G[:, None, :]
    dr = -torch.einsum("bij,bj->bi", R, G)
    return torch.cat([dR.reshape(-1, 9), dr], dim=1)


# ============================================================================ transform
class _Transform(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rows, idx, pose, dims, geo):
        wp = _warp.wp()
        K = _warp.kernels()
        B, N = idx.shape[0], rows.shape[1]
        out = torch.empty((B, N), device=rows.device, dtype=rows.dtype)
        if B > 0:
            _warp.launch(
                K.transform_sdf_kernel,
                (B, N),
                [_warp.arr(rows), _warp.arr(idx), _warp.arr(pose), geo, wp.vec3i(*dims), _warp.arr(out)],
                rows.device,
            )
        ctx.save_for_backward(rows, idx, pose)
        ctx.dims, ctx.geo = dims, geo
        return out

    @staticmethod
    def backward(ctx, grad_out):
        wp = _warp.wp()
        K = _warp.kernels()
        rows, idx, pose = ctx.saved_tensors
        dims = ctx.dims
        want_phi, want_pose = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        B = idx.shape[0]
        grad_out = grad_out.contiguous()
        grad_rows = torch.zeros_like(rows) if want_phi else torch.zeros((1, 1), device=rows.device, dtype=rows.dtype)
        lines = dims[0] * dims[1]
        partial = torch.zeros((B, lines if want_pose else 1, 12), device=rows.device, dtype=rows.dtype)
        if B > 0 and (want_phi or want_pose):
            _warp.launch(
                K.transform_sdf_backward_kernel,
                (B, lines),
                [
                    _warp.arr(rows), _warp.arr(idx), _warp.arr(pose), ctx.geo, wp.vec3i(*dims),
                    _warp.arr(grad_out), int(want_phi), int(want_pose), _warp.arr(grad_rows), _warp.arr(partial),
                ],  # fmt: skip
                rows.device,
            )
        grad_pose = _pose_grad(pose, partial.sum(dim=1)) if want_pose else None
        return (grad_rows if want_phi else None), None, grad_pose, None, None


def transform(phi: torch.Tensor, grid: Grid, q: torch.Tensor) -> torch.Tensor:
    """Rigidly transform an SDF: ``T(q)[phi](x) = phi(R(q)^T (x - r(q)))`` on the same grid.

    Bilinear (2D) / trilinear (3D) interpolation of the node values, with the
    out-of-grid extension ``phi(clamp(p)) + |p - clamp(p)|``.

    Backward: a Warp adjoint launch, one thread per grid line, that scatters the
    output gradient into ``phi`` through the interpolation weights (atomic adds)
    and sums ``dphi/dR``, ``dphi/dr`` per line without atomics; torch autograd
    carries those through the pose parameterisation to ``q``. Differentiable
    in ``phi`` and ``q``.

    Args:
        phi: ``(*Bphi, *grid.shape)`` SDF in the body frame [m].
        grid: the grid of ``phi`` and of the result.
        q: ``(*Bq, 3)`` SE(2) ``[x, y, theta]`` on a 2D grid, ``(*Bq, 7)`` SE(3)
            ``[x, y, z, qx, qy, qz, qw]`` on a 3D grid (quaternion normalised here).
    Returns:
        ``(*broadcast(Bphi, Bq), *grid.shape)``, dtype of ``phi``.
    """
    _check_grid(grid)
    grid.check_sdf(phi, "phi")
    _check_pose(q, grid, "q")
    _check_same_device(phi=phi, q=q)
    batch = torch.broadcast_shapes(_batch_shape(phi, grid.dim), _batch_shape(q, 1))
    rows, idx = _rows_and_index(phi, grid, batch)
    pose = pose_matrix(q.to(phi.dtype), grid).expand(*batch, 12).reshape(-1, 12)
    dims, geo = _internal(grid)
    out = _Transform.apply(rows.contiguous(), idx, pose.contiguous(), dims, _warp.geo_array(geo, phi))
    return out.reshape(*batch, *grid.shape)


# ============================================================================ sampling at points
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
    _check_grid(grid)
    grid.check_sdf(phi, "phi")
    _check_tensor(points, "points")
    _check_same_device(phi=phi, points=points)
    if points.dim() < 2 or points.shape[-1] != grid.dim:
        raise ValueError(f"points must have shape (..., M, {grid.dim}), got {tuple(points.shape)}")
    batch = torch.broadcast_shapes(_batch_shape(phi, grid.dim), _batch_shape(points, 2))
    rows, idx = _rows_and_index(phi, grid, batch)
    M = points.shape[-2]
    pts = points.to(phi.dtype).expand(*batch, M, grid.dim).reshape(-1, M, grid.dim)
    if grid.dim == 2:
        pts = torch.cat([torch.zeros_like(pts[..., :1]), pts], dim=-1)
    dims, geo = _internal(grid)
    out = _Sample.apply(rows.contiguous(), idx, pts.contiguous(), dims, _warp.geo_array(geo, phi))
    return out.reshape(*batch, M)


# ============================================================================ pair functionals
class _Pair:
    """Validated, flattened operands of a pair functional."""

    def __init__(self, phi1, phi2, grid, q1, q2, names):
        n1, n2 = names
        _check_grid(grid)
        grid.check_sdf(phi1, n1)
        grid.check_sdf(phi2, n2)
        if phi1.dtype != phi2.dtype:
            raise TypeError(f"{n1} and {n2} must have the same dtype, got {phi1.dtype} and {phi2.dtype}")
        if q1 is not None:
            _check_pose(q1, grid, "q1")
        if q2 is not None:
            _check_pose(q2, grid, "q2")
        _check_same_device(**{n1: phi1, n2: phi2, "q1": q1, "q2": q2})
        shapes = [_batch_shape(phi1, grid.dim), _batch_shape(phi2, grid.dim)]
        shapes += [_batch_shape(q, 1) for q in (q1, q2) if q is not None]
        self.batch = torch.broadcast_shapes(*shapes)
        self.B = math.prod(self.batch)
        self.grid = grid
        self.dtype, self.device = phi1.dtype, phi1.device
        self.rows1, self.idx1 = _rows_and_index(phi1, grid, self.batch)
        self.rows2, self.idx2 = _rows_and_index(phi2, grid, self.batch)
        self.rows1, self.rows2 = self.rows1.contiguous(), self.rows2.contiguous()
        self.pose1 = self._pose(q1)
        self.pose2 = self._pose(q2)
        self.dims, geo = _internal(grid)
        self.geo = _warp.geo_array(geo, phi1)
        self.geo_list = geo

    def _pose(self, q):
        if q is None:
            return None
        return pose_matrix(q.to(self.dtype), self.grid).expand(*self.batch, 12).reshape(-1, 12).contiguous()

    # ---------------------------------------------------------------- boxes
    def full_box(self):
        d = self.dims
        box = torch.tensor([0, d[0], 0, d[1], 0, d[2]], dtype=torch.int32, device=self.device)
        return box.expand(self.B, 6).contiguous()

    def support_box(self, which, threshold):
        """Node box [i0, i1, j0, j1, k0, k1) per batch item that holds every node x where the
        (posed) operand can be below ``threshold``: phi'(x) < t needs a body node with phi < t
        within one cell of p (interpolation is a convex combination), or, past the grid
        border, within t - min(phi) of it (the extension grows at slope 1).

        Args:
            which: 1 or 2.
            threshold: float, or a (B,) tensor of per-item thresholds.
        Returns:
            (B, 6) int32 node box in the world grid, and (B, 6) body-frame box
            ``[lo (3), hi (3)]`` [m] for the kernels' per-line clipping.
        """
        rows, idx, pose = (self.rows1, self.idx1, self.pose1) if which == 1 else (self.rows2, self.idx2, self.pose2)
        dims = self.dims
        lo = torch.tensor(self.geo_list[:3], dtype=self.dtype, device=self.device)
        h = torch.tensor(self.geo_list[3:], dtype=self.dtype, device=self.device)
        vol = rows.detach().reshape(-1, *dims)
        # Per-axis min profiles: a node slab along axis d holds a node below t iff its
        # profile value is below t, so per-item thresholds cost O(B * n_d), not O(B * N).
        profiles = []
        for d in range(3):
            other = tuple(a for a in (1, 2, 3) if a != d + 1)
            profiles.append(vol.amin(dim=other))  # (R, n_d)
        rmin = profiles[0].amin(dim=1)
        per_item = isinstance(threshold, torch.Tensor)
        if per_item:
            rows_of = idx.long()
            profiles = [pr[rows_of] for pr in profiles]
            rmin = rmin[rows_of]
            t = threshold.detach().to(self.dtype).reshape(-1, 1)
        else:
            t = float(threshold)
        lo_idx, hi_idx = [], []
        for d in range(3):
            m = profiles[d] < t  # (R or B, n_d)
            ar = torch.arange(dims[d], device=self.device)
            lo_idx.append(torch.where(m, ar, dims[d]).amin(dim=1))
            hi_idx.append(torch.where(m, ar, -1).amax(dim=1))
        first = torch.stack(lo_idx, dim=1)  # (R, 3)
        last = torch.stack(hi_idx, dim=1)
        empty = (last < first).any(dim=1)
        tt = t[:, 0] if per_item else torch.full_like(rmin, t)
        ext = torch.clamp(tt - rmin, min=0.0)[:, None]
        body_lo = lo + (first.to(self.dtype) - 1) * h - torch.where(first == 0, ext, 0.0)
        body_hi = lo + (last.to(self.dtype) + 1) * h + torch.where(last == torch.tensor(dims, device=self.device) - 1, ext, 0.0)
        if dims[0] == 1:  # degenerate axis: keep it exactly at its node
            body_lo[:, 0] = lo[0]
            body_hi[:, 0] = lo[0]
        if not per_item:
            body_lo, body_hi, empty = body_lo[idx.long()], body_hi[idx.long()], empty[idx.long()]
        body = torch.cat([body_lo, body_hi], dim=1)
        if pose is not None:
            R = pose[:, :9].detach().reshape(-1, 3, 3)
            r = pose[:, 9:12].detach()
            center = 0.5 * (body_lo + body_hi)
            half = 0.5 * (body_hi - body_lo)
            wc = torch.einsum("bij,bj->bi", R, center) + r
            wh = torch.einsum("bij,bj->bi", R.abs(), half)
            w_lo, w_hi = wc - wh, wc + wh
        else:
            w_lo, w_hi = body_lo, body_hi
        n = torch.tensor(dims, device=self.device)
        i_lo = torch.clamp(torch.floor((w_lo - lo) / h).long(), min=0)
        i_hi = torch.minimum(torch.ceil((w_hi - lo) / h).long() + 1, n)
        if dims[0] == 1:
            i_lo[:, 0], i_hi[:, 0] = 0, 1
        i_hi = torch.where(empty[:, None], i_lo, i_hi)
        box = torch.stack([i_lo[:, 0], i_hi[:, 0], i_lo[:, 1], i_hi[:, 1], i_lo[:, 2], i_hi[:, 2]], dim=1)
        return box.to(torch.int32), body.contiguous()

    @staticmethod
    def intersect(a, b):
        lo = torch.maximum(a[:, 0::2], b[:, 0::2])
        hi = torch.minimum(a[:, 1::2], b[:, 1::2])
        hi = torch.maximum(hi, lo)
        return torch.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1], lo[:, 2], hi[:, 2]], dim=1).contiguous()

    def line_count(self, box, stride=1):
        """Threads per item: the exact maximum on the CPU, the whole grid on CUDA (no host sync)."""
        if box.device.type == "cpu":
            ni = torch.div(box[:, 1] - box[:, 0] + stride - 1, stride, rounding_mode="floor")
            nj = torch.div(box[:, 3] - box[:, 2] + stride - 1, stride, rounding_mode="floor")
            return max(int((ni.clamp(min=0) * nj.clamp(min=0)).max()) if box.shape[0] else 0, 1)
        return -(-self.dims[0] // stride) * -(-self.dims[1] // stride)


class _Cull:
    """Where the kernels may skip work: per-item body boxes of the posed operands (clip each
    grid line to them) and a value above which operand 1 makes the integrand negligible."""

    def __init__(self, pair, body1=None, body2=None, skip=float("inf")):
        dummy = torch.zeros((1, 6), device=pair.device, dtype=pair.dtype)
        self.body1 = body1 if body1 is not None else dummy
        self.body2 = body2 if body2 is not None else dummy
        self.cull1, self.cull2 = int(body1 is not None), int(body2 is not None)
        self.skip = min(float(skip), 1e30)

    def args(self, dtype=None):
        return [self.body1, self.cull1, self.body2, self.cull2]


class _Integrate(torch.autograd.Function):
    """Value and pose gradient in one launch; backward rescales them and launches the phi adjoint."""

    @staticmethod
    def forward(ctx, rows1, rows2, pose1, pose2, pair, box, cull, mode, sharpness, scale):
        wp = _warp.wp()
        K = _warp.kernels()
        B = pair.B
        want_pose = (pose1 is not None and ctx.needs_input_grad[2]) or (pose2 is not None and ctx.needs_input_grad[3])
        lines = pair.line_count(box)
        partial = torch.zeros((B, lines, 25 if want_pose else 1), device=pair.device, dtype=pair.dtype)
        dummy = torch.zeros((1, 12), device=pair.device, dtype=pair.dtype)
        if B > 0:
            _warp.launch(
                K.integrate_pair_kernel,
                (B, lines),
                [
                    _warp.arr(rows1), _warp.arr(pair.idx1), _warp.arr(pose1 if pose1 is not None else dummy),
                    int(pose1 is not None),
                    _warp.arr(rows2), _warp.arr(pair.idx2), _warp.arr(pose2 if pose2 is not None else dummy),
                    int(pose2 is not None),
                    pair.geo, wp.vec3i(*pair.dims), _warp.arr(box), *cull.args(pair.dtype), int(mode),
                    _warp.scalar(sharpness, pair.dtype), _warp.scalar(cull.skip, pair.dtype),
                    int(want_pose), _warp.arr(partial),
                ],  # fmt: skip
                pair.device,
            )
        sums = partial.sum(dim=1, dtype=torch.float64).to(pair.dtype) if B > 0 else partial[:, 0]
        value = sums[:, 0] * scale
        g1 = _pose_grad(pose1, sums[:, 1:13]) * scale if want_pose and pose1 is not None else None
        g2 = _pose_grad(pose2, sums[:, 13:25]) * scale if want_pose and pose2 is not None else None
        ctx.save_for_backward(rows1, rows2, pose1, pose2, box)
        ctx.g1, ctx.g2 = g1, g2
        ctx.pair, ctx.cull, ctx.mode, ctx.sharpness, ctx.scale = pair, cull, mode, sharpness, scale
        return value

    @staticmethod
    def backward(ctx, grad_value):
        wp = _warp.wp()
        K = _warp.kernels()
        rows1, rows2, pose1, pose2, box = ctx.saved_tensors
        pair = ctx.pair
        grad_value = grad_value.contiguous()
        want1, want2 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_rows1 = grad_rows2 = None
        if want1 or want2:
            g1 = torch.zeros_like(rows1) if want1 else torch.zeros((1, 1), device=pair.device, dtype=pair.dtype)
            g2 = torch.zeros_like(rows2) if want2 else torch.zeros((1, 1), device=pair.device, dtype=pair.dtype)
            dummy = torch.zeros((1, 12), device=pair.device, dtype=pair.dtype)
            gv = (grad_value * ctx.scale).to(pair.dtype).contiguous()
            _warp.launch(
                K.integrate_pair_backward_kernel,
                (pair.B, pair.line_count(box)),
                [
                    _warp.arr(rows1), _warp.arr(pair.idx1), _warp.arr(pose1 if pose1 is not None else dummy),
                    int(pose1 is not None),
                    _warp.arr(rows2), _warp.arr(pair.idx2), _warp.arr(pose2 if pose2 is not None else dummy),
                    int(pose2 is not None),
                    pair.geo, wp.vec3i(*pair.dims), _warp.arr(box), *ctx.cull.args(pair.dtype), int(ctx.mode),
                    _warp.scalar(ctx.sharpness, pair.dtype), _warp.scalar(ctx.cull.skip, pair.dtype),
                    _warp.arr(gv), int(want1), int(want2),
                    _warp.arr(g1), _warp.arr(g2),
                ],  # fmt: skip
                pair.device,
            )
            grad_rows1 = g1 if want1 else None
            grad_rows2 = g2 if want2 else None
        gp1 = grad_value[:, None] * ctx.g1 if ctx.g1 is not None and ctx.needs_input_grad[2] else None
        gp2 = grad_value[:, None] * ctx.g2 if ctx.g2 is not None and ctx.needs_input_grad[3] else None
        return grad_rows1, grad_rows2, gp1, gp2, None, None, None, None, None, None


def _integral(mode, phi1, phi2, grid, sharpness, q1, q2, names):
    pair = _Pair(phi1, phi2, grid, q1, q2, names)
    a = _check_sharpness(sharpness, grid)
    from warp_sdf.kernels import sdf_ops as K  # noqa: F401  (constants only)

    box = pair.full_box()
    cull = _Cull(pair)
    if q1 is not None or q2 is not None:
        # Cull on the posed operands: where phi_i' >= delta its sigmoid factor is < CULL_EPS.
        # (The goal region is not culled on: its factor sigmoid(a phi_goal) is ~1 outside it.)
        delta = _CULL_Z / a
        body1 = body2 = None
        if q1 is not None:
            b1, body1 = pair.support_box(1, delta)
            box = pair.intersect(box, b1)
        if q2 is not None and mode == 0:
            b2, body2 = pair.support_box(2, delta)
            box = pair.intersect(box, b2)
        cull = _Cull(pair, body1, body2, skip=delta)
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.pose1, pair.pose2, pair, box, cull, mode, a, grid.cell_volume)
    return value.reshape(pair.batch)


def collision(phi1, phi2, grid: Grid, sharpness=None, q1=None, q2=None) -> torch.Tensor:
    """Pair collision H_coll (paper eq. 7): ``cell_volume * sum_x sigmoid(-a phi1'(x)) sigmoid(-a phi2'(x))``.

    ``phi_i' = T(q_i)[phi_i]`` when ``q_i`` is given (posed inside the kernel,
    nothing materialised), else ``phi_i``. With a pose, the kernel visits only
    the box of nodes where that operand's sigmoid can exceed :data:`CULL_EPS`.

    Backward: value and ``d/dR, d/dr`` of each pose come from the forward launch
    (fused value + gradient, line sums without atomics) and backward only
    rescales them; gradients to ``phi1``/``phi2`` come from an adjoint launch
    over the same box that scatters through the interpolation weights.
    Differentiable in ``phi1``, ``phi2``, ``q1``, ``q2``.

    Args:
        phi1, phi2: ``(*B, *grid.shape)`` SDFs [m] (broadcast against each other and the poses).
        grid: the grid of both SDFs.
        sharpness: sigmoid slope a [1/m], > 0; default ``4 / min(grid.spacing)``.
        q1, q2: optional poses ``(*B, 3|7)`` applied to phi1 / phi2.
    Returns:
        ``(*B,)`` overlap [m^2 in 2D, m^3 in 3D].
    """
    return _integral(0, phi1, phi2, grid, sharpness, q1, q2, ("phi1", "phi2"))


def goal(phi1, phi_goal, grid: Grid, sharpness=None, q1=None, q2=None) -> torch.Tensor:
    """Goal region H_g (paper eq. 8): ``cell_volume * sum_x sigmoid(-a phi1'(x)) sigmoid(a phi_goal'(x))``.

    The part of the object outside the goal region. ``q2`` poses the goal
    region. The fused path culls on the object (``q1``) only. Backward as in
    :func:`collision`.

    Args:
        phi1: ``(*B, *grid.shape)`` object SDF [m].
        phi_goal: ``(*B, *grid.shape)`` goal-region SDF [m].
        sharpness: sigmoid slope a [1/m], > 0; default ``4 / min(grid.spacing)``.
        q1, q2: optional poses of the object / the goal region.
    Returns:
        ``(*B,)`` [m^2 in 2D, m^3 in 3D].
    """
    return _integral(1, phi1, phi_goal, grid, sharpness, q1, q2, ("phi1", "phi_goal"))


def contact(phi1, phi2, grid: Grid, q1=None, q2=None) -> torch.Tensor:
    """Point of contact H_PoC (paper eq. 9): ``min_x |phi1'(x)| + |phi2'(x)|`` over the grid nodes.

    A hard minimum. Its gradient is the gradient of the minimising node's term
    ``|phi1'(x*)| + |phi2'(x*)|`` (exact wherever the minimiser is unique, which
    is almost everywhere; at ties one minimiser is taken). The search runs in
    Warp without gradients; on the fused path a stride-4 pass gives an upper
    bound U and the exact pass then visits only the box where both
    ``phi_i' <= U`` can hold. The value and gradient at x* come from the same
    fused kernel as :func:`collision`. Differentiable in ``phi1``, ``phi2``,
    ``q1``, ``q2``.

    Args:
        phi1, phi2: ``(*B, *grid.shape)`` SDFs [m].
        q1, q2: optional poses ``(*B, 3|7)``.
    Returns:
        ``(*B,)`` [m].
    """
    pair = _Pair(phi1, phi2, grid, q1, q2, ("phi1", "phi2"))
    box = pair.full_box()
    cull = _Cull(pair)
    if q1 is not None or q2 is not None:
        coarse, _ = _min_search(pair, box, cull, stride=4)
        slack = 1e-5 * max(grid.spacing) + 1e-6 * coarse.abs()
        thr = coarse + slack
        body1 = body2 = None
        if q1 is not None:
            b1, body1 = pair.support_box(1, thr)
            box = pair.intersect(box, b1)
        if q2 is not None:
            b2, body2 = pair.support_box(2, thr)
            box = pair.intersect(box, b2)
        cull = _Cull(pair, body1, body2)
    _, arg = _min_search(pair, box, cull, stride=1)
    d = pair.dims
    k = arg % d[2]
    j = (arg // d[2]) % d[1]
    i = arg // (d[1] * d[2])
    node_box = torch.stack([i, i + 1, j, j + 1, k, k + 1], dim=1).to(torch.int32).contiguous()
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.pose1, pair.pose2, pair, node_box, _Cull(pair), 2, 1.0, 1.0)
    return value.reshape(pair.batch)


def _min_search(pair, box, cull, stride):
    wp = _warp.wp()
    K = _warp.kernels()
    lines = pair.line_count(box, stride)
    line_min = torch.full((pair.B, lines), float("inf"), device=pair.device, dtype=pair.dtype)
    line_arg = torch.zeros((pair.B, lines), device=pair.device, dtype=torch.int32)
    dummy = torch.zeros((1, 12), device=pair.device, dtype=pair.dtype)
    if pair.B > 0:
        _warp.launch(
            K.min_pair_kernel,
            (pair.B, lines),
            [
                _warp.arr(pair.rows1.detach()), _warp.arr(pair.idx1),
                _warp.arr(pair.pose1.detach() if pair.pose1 is not None else dummy), int(pair.pose1 is not None),
                _warp.arr(pair.rows2.detach()), _warp.arr(pair.idx2),
                _warp.arr(pair.pose2.detach() if pair.pose2 is not None else dummy), int(pair.pose2 is not None),
                pair.geo, wp.vec3i(*pair.dims), _warp.arr(box), *cull.args(pair.dtype), int(stride),
                _warp.arr(line_min), _warp.arr(line_arg),
            ],  # fmt: skip
            pair.device,
        )
    best, which = line_min.min(dim=1)
    arg = torch.gather(line_arg, 1, which[:, None])[:, 0].long()
    return best, arg
