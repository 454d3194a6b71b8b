"""``transform``: an SDF resampled under a rigid pose, and its launch (internal; public through
:mod:`warp_sdf.ops`). The kernels are :mod:`warp_sdf.kernels.transform`."""

from __future__ import annotations

import torch

from warp_sdf import _warp
from warp_sdf._inputs import (
    broadcast_batches,
    check_grid,
    check_pose,
    check_same_device,
    check_sdf,
    flat_poses,
    full_box,
    internal_layout,
    leading_shape,
    pose_rows,
    rows_and_index,
    sum_lines,
)
from warp_sdf.grid import Grid

__all__ = [
    "LAUNCH_MAX_THREADS",
    "QUAD_MIN_OUTPUTS",
    "QUAD_REUSE",
    "TRANSFORM_BLOCK",
    "TRANSFORM_RUN",
    "build_quads",
    "transform",
    "transform_launch",
    "transform_operands",
    "transform_run",
]


#: ``transform`` reads corner quads (``make_quads_kernel``) when each float32 SDF row serves at
#: least this many poses, per device type (absent: never): the quads are 4x the SDF, so they
#: pay off only when reused. Each quad is one 16-byte load (``load_quad``) instead of four
#: (measured per device in docs/benchmarks.md).
QUAD_REUSE = {"cpu": 4, "cuda": 4}


#: ... and when the call has at least this many outputs: below it the quad build's extra
#: launch costs more host time than the quads save.
QUAD_MIN_OUTPUTS = 1 << 16


def _use_quads(rows, idx):
    """Whether ``transform`` reads SDF rows (R, N) for batch index ``idx`` through corner quads."""
    reuse = QUAD_REUSE.get(rows.device.type)
    return (rows.dtype == torch.float32 and reuse is not None and idx.shape[0] >= reuse * rows.shape[0]
            and idx.shape[0] * rows.shape[1] >= QUAD_MIN_OUTPUTS)


def build_quads(rows, dims):
    """Corner quads (R, quad_count, 4) of float32 SDF rows (R, N), built for this call (one
    launch; in 3D bricked, ``kernels.transform.brick_index``)."""
    K = _warp.kernels()
    q = torch.empty((rows.shape[0], K.quad_count(dims), 4), device=rows.device, dtype=torch.float32)
    if rows.numel():
        _warp.launch(K.make_quads_kernel, tuple(rows.shape), [rows.detach(), _warp.wp().vec3i(*dims), _warp.VecView(q)],
                     rows.device)
    return q


# ============================================================================ transform
#: Threads of one 1D Warp launch (wp.tid() is a 32-bit int): larger transform batches go in chunks.
LAUNCH_MAX_THREADS = 2**31 - 1

# Launch shape of the transform kernels per device type, chosen by a sweep of run lengths and
# block sizes on an H100 (quads, 3D 64^3 batch 64 / 2D 140^2 batch 1024; the sweep and its
# numbers: docs/benchmarks.md):
# - TRANSFORM_RUN: output nodes per thread, (2D, 3D). Long runs amortise the per-thread setup;
#   in 3D 16 keeps enough threads in flight for a batch of 64.
# - TRANSFORM_BLOCK: CUDA threads per block of the quad kernel, smaller than Warp's default
#   256. (The scalar kernel, float64 and small batches, keeps 256: another block size builds
#   another copy of its whole module.)
TRANSFORM_RUN = {"cpu": (32, 32), "cuda": (32, 16)}
TRANSFORM_BLOCK = {"cuda": 128}


def transform_run(device_type: str, dims) -> int:
    """Output nodes per thread of the transform kernels on internal grid dims (``TRANSFORM_RUN``;
    the CPU's for a device type it does not list)."""
    runs = TRANSFORM_RUN.get(device_type, TRANSFORM_RUN["cpu"])
    return runs[0] if dims[0] == 1 else runs[1]


def transform_launch(rows, idx, pose, geo, dims, out, quads=None, run=None):
    """The forward transform launch into ``out`` (B, N): ``transform_quads_kernel`` when corner
    quads are given, else ``transform_sdf_kernel``; ``run`` nodes per thread (default
    ``TRANSFORM_RUN`` of the device). Shared by :func:`transform` and the kernel benchmarks
    (:mod:`warp_sdf._bench_api`).
    A 1D Warp launch has at most 2^31 threads, so a larger batch goes in chunks."""
    K = _warp.kernels()
    B = idx.shape[0]
    if B == 0:
        return out
    run = transform_run(rows.device.type, dims) if run is None else int(run)
    per_item = K.transform_threads(dims, run)
    rcp = _warp.wp().vec3d(*K.transform_rcp(dims, per_item))
    if quads is None:
        src, kernel = rows, K.transform_sdf_kernel
    else:
        # load_quad reads 16 bytes at a time: the quads must be contiguous and 16-byte aligned
        if not quads.is_contiguous() or quads.data_ptr() % 16 or quads.shape[1] != K.quad_count(dims):
            raise RuntimeError("corner quads must be a contiguous, 16-byte aligned (R, quad_count, 4) tensor")
        if out.stride(1) != 1:
            raise RuntimeError("the quad kernel writes rows of out as contiguous float32")
        src, kernel = quads.view(-1), K.transform_quads_kernel
    chunk = max(1, LAUNCH_MAX_THREADS // per_item)
    wdims = _warp.wp().vec3i(*dims)
    for b0 in range(0, B, chunk):
        b1 = min(B, b0 + chunk)
        sl = slice(b0, b1) if (b0, b1) != (0, B) else slice(None)
        _warp.launch(kernel, ((b1 - b0) * per_item,), [src, idx[sl], pose[sl], geo, wdims, run, per_item, rcp, out[sl]],
                     rows.device, block_dim=None if quads is None else TRANSFORM_BLOCK.get(rows.device.type))
    return out


class _Transform(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rows, idx, qf, pose, grid, dims, geo, quads):
        out = torch.empty((idx.shape[0], rows.shape[1]), device=rows.device, dtype=rows.dtype)
        transform_launch(rows, idx, pose, geo, dims, out, quads)
        ctx.save_for_backward(rows, idx, qf, pose)
        ctx.grid, ctx.dims, ctx.geo = grid, dims, geo
        return out

    @staticmethod
    def backward(ctx, grad_out):
        wp = _warp.wp()
        K = _warp.kernels()
        rows, idx, qf, pose = ctx.saved_tensors
        dims = ctx.dims
        want_phi, want_pose = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        B = idx.shape[0]
        # torch may hand a stride-0 (expanded) gradient: the kernel needs real rows
        grad_out = grad_out.clone(memory_format=torch.contiguous_format) if not grad_out.is_contiguous() else grad_out
        grad_rows = torch.zeros_like(rows) if want_phi else rows.new_zeros((1, 1))
        lines = dims[0] * dims[1]
        partial = rows.new_empty((B, lines if want_pose else 1, 12))  # every line is written
        if B > 0 and (want_phi or want_pose):
            _warp.launch(
                K.transform_sdf_backward_kernel,
                (B, lines),
                [rows, idx, pose, ctx.geo, wp.vec3i(*dims), grad_out, int(want_phi), int(want_pose), grad_rows, partial],
                rows.device,
            )
        grad_q = None
        if want_pose:
            box = full_box(B, dims, rows.device)
            _, grad_q, _ = sum_lines(partial, box, 1, -1, [(qf.detach(), pose, 0)], ctx.grid.dim == 3, 1.0,
                                      rows.dtype, rows.device)
        return (grad_rows if want_phi else None), None, grad_q, None, None, None, None, None


def transform_operands(phi, grid, q, validate=True):
    """What the transform launch takes, from validated inputs: (batch shape, SDF rows (R, N),
    row index (B,), flat poses (B, P), pose rows (B, 12), their ``PoseCheck`` (a no-op unless
    ``validate``), internal dims, geo tensor, corner quads or None). Shared by
    :func:`transform` and the benchmarks (:mod:`warp_sdf._bench_api`)."""
    batch = broadcast_batches(phi=leading_shape(phi, grid.dim), q=leading_shape(q, 1))
    rows, idx = rows_and_index(phi, grid, batch)
    qf = flat_poses(q, phi.dtype, batch, grid.pose_size())
    (pose,), check = pose_rows(grid, ["q"], qf.detach(), validate=validate)
    dims, geo = internal_layout(grid)
    rows = rows.contiguous()
    quads = build_quads(rows, dims) if _use_quads(rows, idx) else None
    return batch, rows, idx, qf, pose, check, dims, _warp.geo_array(geo, phi), quads


def transform(phi: torch.Tensor, grid: Grid, q: torch.Tensor, validate: bool = True) -> torch.Tensor:
    """Rigidly transform an SDF: ``T(q)[phi](x) = phi(R(q)^T (x - r(q)))`` on the same grid.

    Bilinear (2D) / trilinear (3D) interpolation of the node values, with the
    out-of-grid extension ``phi(clamp(p)) + |p - clamp(p)|``.

    Backward: a Warp adjoint launch, one thread per grid line, scatters the
    output gradient into ``phi`` through the interpolation weights (atomic adds)
    and sums ``dphi/dR``, ``dphi/dr`` per line without atomics; a second small
    launch maps those sums through the pose parameterisation to ``q``.
    Differentiable in ``phi`` and ``q``.

    Args:
        phi: ``(*Bphi, *grid.shape)`` SDF in the body frame [m].
        grid: the grid of ``phi`` and of the result.
        q: ``(*Bq, 3)`` SE(2) ``[x, y, theta]`` on a 2D grid, ``(*Bq, 7)`` SE(3)
            ``[x, y, z, qx, qy, qz, qw]`` on a 3D grid (quaternion normalised here).
        validate: check the pose values (finite; in SE(3) a nonzero quaternion) and raise
            ``ValueError`` for a bad one. The check costs one host sync per call (on CUDA it
            waits for the pose kernel); pass ``False`` in a loop whose poses were checked
            once. Unchecked, a bad pose is not reported and its item is computed at the
            identity pose. Types and shapes are always checked.
    Returns:
        ``(*broadcast(Bphi, Bq), *grid.shape)``, dtype of ``phi``.
    """
    check_grid(grid)
    check_sdf(grid, phi, "phi")
    check_pose(q, grid, "q")
    check_same_device(phi=phi, q=q)
    batch, rows, idx, qf, pose, check, dims, geo_t, quads = transform_operands(phi, grid, q, validate)
    if torch.is_grad_enabled() and (phi.requires_grad or q.requires_grad):
        out = _Transform.apply(rows, idx, qf, pose, grid, dims, geo_t, quads)
    else:  # no graph to record: the same launch without autograd's per-call cost
        out = transform_launch(rows, idx, pose, geo_t, dims, rows.new_empty((idx.shape[0], rows.shape[1])), quads)
    check()
    return out.reshape(*batch, *grid.shape)
