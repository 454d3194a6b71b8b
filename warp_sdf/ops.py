"""Differentiable SDF ops: rigid transforms and the analytic functionals (paper section 6).

Each public function validates its inputs, flattens batches to rows, and calls a
private ``torch.autograd.Function`` that launches the Warp kernels of
``warp_sdf.kernels.sdf_ops``. A call costs a handful of launches and one
device sync (the pose kernel validates the poses and the caller reads its flags), so the ops stay cheap inside a planner's
loop on the GPU too. Poses are turned into ``world_T_body`` rows by a kernel;
the kernels sum ``dF/dR``, ``dF/dr`` per grid line, and one more kernel maps
those through the pose parameterisation (SE(2) angle; SE(3) quaternion and
its normalisation) to ``dF/dq``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from warp_sdf import _warp
from warp_sdf.grid import Grid

__all__ = ["transform", "collision", "goal", "contact", "sample", "CULL_EPS"]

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


def _check_sdf(grid, phi, name):
    """``grid.check_sdf`` plus the kernels' dtypes: float32 or float64 (a float16 or bfloat16
    SDF would otherwise reach a kernel overload that does not exist, or be misread)."""
    grid.check_sdf(phi, name)
    if phi.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {phi.dtype}")


def _check_grid(grid):
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a warp_sdf.Grid, got {type(grid).__name__}")


def _check_same_device(**tensors):
    devs = {name: t.device for name, t in tensors.items() if t is not None}
    if len(set(devs.values())) > 1:
        desc = ", ".join(f"{n} on {d}" for n, d in devs.items())
        raise ValueError(f"all tensors must be on one device, got {desc}")


def _check_pose(q, grid, name):
    """Type and shape of a pose tensor (values are checked by ``pose_matrix_kernel``)."""
    _check_tensor(q, name)
    size = grid.pose_size()
    if q.dim() == 0 or q.shape[-1] != size:
        kind = "SE(2) [x, y, theta]" if grid.dim == 2 else "SE(3) [x, y, z, qx, qy, qz, qw]"
        raise ValueError(
            f"{name} must have a last dimension of {size} ({kind}) on a {grid.dim}D grid, got shape {tuple(q.shape)}"
        )


def _raise_pose_flags(flags, names):
    """Raise for the validation bits that pose_matrix_kernel set (a list of ints, per name)."""
    for name, bits in zip(names, flags):
        if bits & 1:
            raise ValueError(f"{name} contains NaN or infinite values")
        if bits & 2:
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


def _broadcast_batches(**shapes):
    """NumPy broadcasting of the batch shapes (in plain Python: torch's helper is slow for a
    per-call check), or a ValueError naming the arguments whose batches clash."""
    values = list(shapes.values())
    n = max(len(s) for s in values)
    out = []
    for k in range(n):
        d = 1
        for s in values:
            j = len(s) - n + k
            if j >= 0 and s[j] != 1:
                if d != 1 and s[j] != d:
                    desc = ", ".join(f"{name} {tuple(v)}" for name, v in shapes.items())
                    raise ValueError(f"batch shapes do not broadcast: {desc}")
                d = s[j]
        out.append(d)
    return torch.Size(out)


def _batch_shape(t, trailing):
    return tuple(t.shape[: t.dim() - trailing])


_INDEX_CACHE: dict = {}


def _rows_and_index(phi, grid, batch_shape):
    """phi (*Bphi, *grid) -> rows (R, N) and, for each broadcast batch item, its row index (B,) int32."""
    bphi = _batch_shape(phi, grid.dim)
    rows = phi.reshape(-1, grid.node_count)
    key = (bphi, tuple(batch_shape), str(phi.device))
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        idx = torch.arange(rows.shape[0], device=phi.device, dtype=torch.int32).reshape(bphi)
        idx = idx.expand(batch_shape).reshape(-1).contiguous()
        if len(_INDEX_CACHE) > 256:
            _INDEX_CACHE.clear()
        _INDEX_CACHE[key] = idx
    return rows, idx


def _flat_poses(q, dtype, batch, size):
    """(*Bq, P) -> (B, P) contiguous in dtype; differentiable (expand / reshape). A pose that
    already has the broadcast shape, dtype and layout is used as it is (no autograd nodes)."""
    if q.dtype == dtype and q.shape == (*batch, size) and q.is_contiguous():
        return q if q.dim() == 2 else q.reshape(-1, size)
    return q.to(dtype).expand(*batch, size).reshape(-1, size).contiguous()


def _pose_rows(grid, names, *qs):
    """world_T_body rows (B, 12) of one or two flat pose tensors (B, P), in one Warp launch
    and with no autograd (gradients go through ``sum_lines_kernel``), and the
    :class:`_PoseCheck` of their values: the same launch validates the poses (and writes
    identity rows for bad ones, so that later launches stay in bounds); calling the check
    raises for bad values. Returns ``(rows, check)``."""
    qf = qs[0]
    rows = [torch.empty((q.shape[0], 12), device=q.device, dtype=q.dtype) for q in qs]
    flags = None
    if qf.shape[0]:
        flags = torch.zeros(2, dtype=torch.int32, device=qf.device)
        q2 = qs[1] if len(qs) > 1 else qf
        r2 = rows[1] if len(qs) > 1 else rows[0]
        _warp.launch(
            _warp.kernels().pose_matrix_kernel, (len(qs), qf.shape[0]),
            [qf, q2, int(grid.dim == 3), rows[0], r2, flags], qf.device,
        )
    return rows, _PoseCheck(flags, names)


class _SlotRing:
    """A fixed set of reusable slots (made by ``make``), handed out one pending user at a time:
    :meth:`acquire` gives a free slot, or a fresh one when all are in use (so a slot is never
    shared, whatever the number of pending users or threads); :meth:`release` returns it."""

    def __init__(self, size, make):
        self._make = make
        self._slots = [make() for _ in range(size)]
        self._free = list(range(size))
        self._lock = __import__("threading").Lock()

    def acquire(self):
        """(index or None for a fresh slot, slot)."""
        with self._lock:
            if self._free:
                i = self._free.pop()
                return i, self._slots[i]
        return None, self._make()

    def release(self, index):
        if index is not None:
            with self._lock:
                self._free.append(index)


class _PoseCheck:
    """The validation flags of one pose launch, read as late as possible.

    On CUDA the flags are copied into a pinned host slot and an event is recorded right
    after the pose launch; calling the check waits for that event only, so an op can queue
    its main kernels first and the GPU is never left idle while the host reads the flags
    (a plain ``tolist`` there cost the dense transform ~0.1 ms per call). Ops call it
    before they return, so a bad pose still raises from the call that passed it. The slot
    (pinned flags + event, from a per-device :class:`_SlotRing`) is released once read, or
    when the check is dropped unread. On the CPU the flags are read directly."""

    _RING = 64  # pinned slots per device
    _rings: dict = {}
    _lock = __import__("threading").Lock()

    def __init__(self, flags, names):
        self.names = names
        self.host, self.event, self._ring, self._slot = flags, None, None, None
        if flags is not None and flags.device.type == "cuda":
            index = flags.device.index if flags.device.index is not None else torch.cuda.current_device()
            ring = _PoseCheck._rings.get(index)
            if ring is None:
                with _PoseCheck._lock:
                    ring = _PoseCheck._rings.get(index)
                    if ring is None:
                        ring = _PoseCheck._rings[index] = _SlotRing(self._RING, lambda: (
                            torch.zeros(2, dtype=torch.int32, pin_memory=True), torch.cuda.Event()))
            self._ring = ring
            self._slot, (self.host, self.event) = ring.acquire()
            self.host.copy_(flags, non_blocking=True)
            self.event.record(torch.cuda.current_stream(index))

    def _release(self):
        if self._ring is not None:
            ring, self._ring = self._ring, None
            ring.release(self._slot)

    def __call__(self):
        if self.host is None:
            return
        try:
            if self.event is not None:
                self.event.synchronize()
            bits = self.host.tolist()
        finally:
            self.host = None  # read once: the slot may be handed out again now
            self._release()
        _raise_pose_flags(bits, self.names)

    def __del__(self):
        self._release()


def _sum_lines(partial, box, segs, value_col, grads, se3, scale, dtype, device):
    """The tiled per-item reduction of ``partial`` (B, L, C) over box lines (``sum_lines_kernel``):
    value (B,) (None when value_col < 0) and, for each (q, pose, column) in ``grads`` (at most
    two; None entries skipped), dF/dq (B, P)."""
    B = partial.shape[0]
    value = torch.empty(B, device=device, dtype=dtype) if value_col >= 0 else _constant("v", (1,), 0.0, device, dtype)
    args, outs = [], []
    for g in (list(grads) + [None, None])[:2]:
        if g is None:
            args += [_constant("q", (1, 7), 0.0, device, dtype), _constant("pose", (1, 12), 0.0, device, dtype), -1]
            outs.append(None)
        else:
            q, pose, col = g
            args += [q, pose, int(col)]
            outs.append(torch.empty_like(q))
    dq = [o if o is not None else _constant("dq", (1, 7), 0.0, device, dtype) for o in outs]
    if B:
        _warp.launch(
            _warp.kernels().sum_lines_kernel, B,
            [partial, box, int(segs), int(value_col), *args, int(se3), _warp.scalar(scale, dtype), value, dq[0], dq[1]],
            device, tiled=True,
        )
    return (value if value_col >= 0 else None), outs[0], outs[1]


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


# ============================================================================ derived data
import weakref

# Data derived from an SDF tensor (min profiles, corner quads), reused while that tensor
# object is alive and unmodified (its _version counts in-place writes). Keyed by id() with
# a weak reference that drops the entry when the tensor dies (tensors can't be
# WeakKeyDictionary keys: their == is elementwise).
_DERIVED: dict = {}


def _derived(phi, kind, dims, build):
    """``build()`` for ``phi``, cached per (tensor, kind) while phi is alive and unmodified:
    same object, version counter, storage address, shape, strides and dtype. (Writes that
    bypass the version counter, such as through ``.data`` or a NumPy view, are not seen,
    as with autograd's own saved-tensor checks.)"""
    key = (id(phi), kind)
    state = (phi._version, phi.data_ptr(), tuple(phi.shape), phi.stride(), phi.dtype, tuple(dims))
    hit = _DERIVED.get(key)
    if hit is not None and hit[0]() is phi and hit[1] == state:
        return hit[2]
    value = build()
    ref = weakref.ref(phi, lambda _, key=key: _DERIVED.pop(key, None))
    _DERIVED[key] = (ref, state, value)
    return value


#: ``transform`` reads corner quads (``make_quads_kernel``) when each float32 SDF row serves at
#: least this many poses, per device type (absent: never): the quads are 4x the SDF, so they
#: pay off only when reused. Each quad is one 16-byte load (``load_quad``); on an H100 the
#: quad kernel takes 0.11 ms where the scalar one takes 0.19 (3D 64^3 batch 64, runs of 16),
#: on the CPU it saves ~15 %.
QUAD_REUSE = {"cpu": 4, "cuda": 4}


#: ... and when the call has at least this many outputs: below it the quad build's extra
#: launch costs more host time than the quads save (CPU, 2D 4x4 batch 8: 25 us of 114).
QUAD_MIN_OUTPUTS = 1 << 16


def _use_quads(rows, idx):
    """Whether ``transform`` reads SDF rows (R, N) for batch index ``idx`` through corner quads."""
    reuse = QUAD_REUSE.get(rows.device.type)
    return (rows.dtype == torch.float32 and reuse is not None and idx.shape[0] >= reuse * rows.shape[0]
            and idx.shape[0] * rows.shape[1] >= QUAD_MIN_OUTPUTS)


def _quads(rows, dims):
    """Corner quads (R, quad_count, 4) of float32 SDF rows (R, N), built for this call (one
    launch; in 3D bricked, ``kernels.sdf_ops.brick_index``)."""
    K = _warp.kernels()
    q = torch.empty((rows.shape[0], K.quad_count(dims), 4), device=rows.device, dtype=torch.float32)
    if rows.numel():
        _warp.launch(K.make_quads_kernel, tuple(rows.shape), [rows.detach(), _warp.wp().vec3i(*dims), _warp.VecView(q)],
                     rows.device)
    return q


# ============================================================================ transform
#: Threads of one 1D Warp launch (wp.tid() is a 32-bit int): larger transform batches go in chunks.
LAUNCH_MAX_THREADS = 2**31 - 1

# Launch shape of the transform kernels per device type, measured with
# scripts/transform_sweep.py (H100, quads, 3D 64^3 batch 64 / 2D 140^2 batch 1024; details in
# docs/benchmarks.md):
# - TRANSFORM_RUN: output nodes per thread, (2D, 3D). Long runs amortise the per-thread setup:
#   2D runs of 16 / 32 take 0.105 / 0.087 ms; in 3D 16 and 32 are within 3 %, and a 64^3
#   batch-64 call still has 1 M threads at 16.
# - TRANSFORM_BLOCK: CUDA threads per block of the quad kernel; 64 or 128 beat Warp's
#   default 256 by 7-8 % (3D: 0.107 against 0.115 ms). (The scalar kernel, float64 and small
#   batches, keeps 256: another block size builds another copy of its whole module.)
TRANSFORM_RUN = {"cpu": (32, 32), "cuda": (32, 16)}
TRANSFORM_BLOCK = {"cuda": 128}


def transform_run(device_type: str, dims) -> int:
    """Output nodes per thread of the transform kernels on internal grid dims (``TRANSFORM_RUN``)."""
    runs = TRANSFORM_RUN.get(device_type)
    if runs is None:
        return _warp.kernels().RUN_LENGTH
    return runs[0] if dims[0] == 1 else runs[1]


def transform_launch(rows, idx, pose, geo, dims, out, quads=None, run=None):
    """The forward transform launch into ``out`` (B, N): ``transform_quads_kernel`` when corner
    quads are given, else ``transform_sdf_kernel``; ``run`` nodes per thread (default
    ``TRANSFORM_RUN`` of the device). Shared by :func:`transform` and the kernel benchmarks.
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
        wp = _warp.wp()
        K = _warp.kernels()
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
            box = _full_box(B, dims, rows.device)
            _, grad_q, _ = _sum_lines(partial, box, 1, -1, [(qf.detach(), pose, 0)], ctx.grid.dim == 3, 1.0,
                                      rows.dtype, rows.device)
        return (grad_rows if want_phi else None), None, grad_q, None, None, None, None, None


def _transform_operands(phi, grid, q):
    """What the transform launch takes, from validated inputs: (batch shape, SDF rows (R, N),
    row index (B,), flat poses (B, P), pose rows (B, 12), their :class:`_PoseCheck`, internal
    dims, geo tensor, corner quads or None). Shared by :func:`transform` and the benchmarks."""
    batch = _broadcast_batches(phi=_batch_shape(phi, grid.dim), q=_batch_shape(q, 1))
    rows, idx = _rows_and_index(phi, grid, batch)
    qf = _flat_poses(q, phi.dtype, batch, grid.pose_size())
    (pose,), check = _pose_rows(grid, ["q"], qf.detach())
    dims, geo = _internal(grid)
    rows = rows.contiguous()
    quads = _quads(rows, dims) if _use_quads(rows, idx) else None
    return batch, rows, idx, qf, pose, check, dims, _warp.geo_array(geo, phi), quads


def transform(phi: torch.Tensor, grid: Grid, q: torch.Tensor) -> torch.Tensor:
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
    Returns:
        ``(*broadcast(Bphi, Bq), *grid.shape)``, dtype of ``phi``.
    """
    _check_grid(grid)
    _check_sdf(grid, phi, "phi")
    _check_pose(q, grid, "q")
    _check_same_device(phi=phi, q=q)
    batch, rows, idx, qf, pose, check, dims, geo_t, quads = _transform_operands(phi, grid, q)
    if torch.is_grad_enabled() and (phi.requires_grad or q.requires_grad):
        out = _Transform.apply(rows, idx, qf, pose, grid, dims, geo_t, quads)
    else:  # no graph to record: the same launch without autograd's per-call cost
        out = transform_launch(rows, idx, pose, geo_t, dims, rows.new_empty((idx.shape[0], rows.shape[1])), quads)
    check()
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
    _check_sdf(grid, phi, "phi")
    _check_tensor(points, "points")
    _check_same_device(phi=phi, points=points)
    if points.dim() < 2 or points.shape[-1] != grid.dim:
        raise ValueError(f"points must have shape (..., M, {grid.dim}), got {tuple(points.shape)}")
    batch = _broadcast_batches(phi=_batch_shape(phi, grid.dim), points=_batch_shape(points, 2))
    rows, idx = _rows_and_index(phi, grid, batch)
    M = points.shape[-2]
    pts = points.to(phi.dtype).expand(*batch, M, grid.dim).reshape(-1, M, grid.dim)
    if grid.dim == 2:
        pts = torch.cat([torch.zeros_like(pts[..., :1]), pts], dim=-1)
    dims, geo = _internal(grid)
    out = _Sample.apply(rows.contiguous(), idx, pts.contiguous(), dims, _warp.geo_array(geo, phi))
    return out.reshape(*batch, M)


# ============================================================================ pair functionals
def _profiles(phi, rows, dims):
    """Per row, the minimum of the SDF over each node slab of each axis: (R, n0 + n1 + n2)."""

    def build():
        vol = rows.detach().reshape(-1, *dims)
        return torch.cat([vol.amin(dim=(2, 3)), vol.amin(dim=(1, 3)), vol.amin(dim=(1, 2))], dim=1).contiguous()

    return _derived(phi, "profiles", dims, build)


#: Nodes per work row of the fused kernels, per device type: each grid line is cut into runs
#: of about this many nodes so that a batch keeps enough threads in flight on a GPU; on the
#: CPU (absent here) a line is one row.
SEGMENT_NODES = {"cuda": 32}

_CONSTANTS: dict = {}


def _constant(kind, shape, value, device, dtype):
    """A cached read-only tensor filled with ``value`` (placeholders and thresholds the
    kernels only read): one allocation and fill per distinct (shape, value), not per call."""
    key = (kind, tuple(shape), float(value), str(device), dtype)
    t = _CONSTANTS.get(key)
    if t is None:
        if len(_CONSTANTS) > 256:
            _CONSTANTS.clear()
        t = _CONSTANTS[key] = torch.full(tuple(shape), float(value), device=device, dtype=dtype)
    return t


def _full_box(B, dims, device):
    """(B, 6) int32 node box of the whole grid, cached and read-only (the kernels never write it)."""
    key = ("box", B, tuple(dims), str(device), torch.int32)
    t = _CONSTANTS.get(key)
    if t is None:
        if len(_CONSTANTS) > 256:
            _CONSTANTS.clear()
        row = torch.tensor([[0, dims[0], 0, dims[1], 0, dims[2]]], dtype=torch.int32)
        t = _CONSTANTS[key] = row.expand(B, 6).contiguous().to(device)
    return t


class _Pair:
    """Validated, flattened operands of a pair functional, and the culling boxes of the fused path."""

    def __init__(self, phi1, phi2, grid, q1, q2, names):
        n1, n2 = names
        _check_grid(grid)
        _check_sdf(grid, phi1, n1)
        _check_sdf(grid, phi2, n2)
        if phi1.dtype != phi2.dtype:
            raise TypeError(f"{n1} and {n2} must have the same dtype, got {phi1.dtype} and {phi2.dtype}")
        if q1 is not None:
            _check_pose(q1, grid, "q1")
        if q2 is not None:
            _check_pose(q2, grid, "q2")
        _check_same_device(**{n1: phi1, n2: phi2, "q1": q1, "q2": q2})
        shapes = {n1: _batch_shape(phi1, grid.dim), n2: _batch_shape(phi2, grid.dim)}
        shapes.update({n: _batch_shape(q, 1) for n, q in (("q1", q1), ("q2", q2)) if q is not None})
        self.batch = _broadcast_batches(**shapes)
        self.B = math.prod(self.batch)
        self.grid = grid
        self.phi = (phi1, phi2)
        self.dtype, self.device = phi1.dtype, phi1.device
        self.rows1, self.idx1 = _rows_and_index(phi1, grid, self.batch)
        self.rows2, self.idx2 = _rows_and_index(phi2, grid, self.batch)
        self.rows1, self.rows2 = self.rows1.contiguous(), self.rows2.contiguous()
        P = grid.pose_size()
        self.q1 = _flat_poses(q1, self.dtype, self.batch, P) if q1 is not None else None
        self.q2 = _flat_poses(q2, self.dtype, self.batch, P) if q2 is not None else None
        posed = [(n, q) for n, q in (("q1", self.q1), ("q2", self.q2)) if q is not None]
        rows, self.check = [], _PoseCheck(None, ())
        if posed:
            rows, self.check = _pose_rows(grid, [n for n, _ in posed], *[q.detach() for _, q in posed])
        got = dict(zip([n for n, _ in posed], rows))
        self.pose1, self.pose2 = got.get("q1"), got.get("q2")
        self.dims, geo = _internal(grid)
        self.geo = _warp.geo_array(geo, phi1)
        self._dummy_pose = _constant("pose", (1, 12), 0.0, self.device, self.dtype)

    def operand(self, which):
        """(rows, idx, pose-or-dummy, posed flag) of operand 1 or 2, as the kernels take them."""
        rows, idx, pose = (self.rows1, self.idx1, self.pose1) if which == 1 else (self.rows2, self.idx2, self.pose2)
        return [rows, idx, pose if pose is not None else self._dummy_pose, int(pose is not None)]

    def full_box(self):
        """(B, 6) node box of the whole grid (cached, read-only)."""
        return _full_box(self.B, self.dims, self.device)

    def support(self, which, culled):
        """(min profiles or a placeholder, idx, pose-or-dummy) of operand ``which``, as the
        box-shrinking kernels take them."""
        rows, idx, pose, _ = self.operand(which)
        prof = _profiles(self.phi[which - 1], rows, self.dims) if culled else \
            _constant("profile", (1, 1), 0.0, self.device, self.dtype)
        return [prof, idx, pose]

    def cull(self, threshold1=None, threshold2=None, skip=float("inf")):
        """The (box, :class:`_Cull`) of the fused path: the grid shrunk (one ``box_kernel``
        launch) to where posed operand 1 can be below ``threshold1`` and operand 2 below
        ``threshold2`` (floats, (B,) tensors or None for no culling on that operand), and
        their body-frame boxes for per-line clipping. See ``shrink_to_support`` for why
        nothing that could pass is dropped."""
        if threshold1 is None and threshold2 is None:
            return self.full_box(), _Cull(self, skip=skip)
        box = torch.empty((self.B, 6), device=self.device, dtype=torch.int32)
        body = torch.empty((2, self.B, 6), device=self.device, dtype=self.dtype)
        args = []
        for which, thr in ((1, threshold1), (2, threshold2)):
            if thr is None:
                args += [*self.support(which, False), _constant("threshold", (1,), 0.0, self.device, self.dtype), 0]
                continue
            if not self.operand(which)[3]:
                raise AssertionError("culling needs a posed operand")
            if isinstance(thr, torch.Tensor):
                thr = thr.detach().to(self.dtype).contiguous()
            else:
                thr = _constant("threshold", (self.B,), thr, self.device, self.dtype)
            args += [*self.support(which, True), thr, 1]
        if self.B:
            _warp.launch(
                _warp.kernels().box_kernel, self.B,
                [*args, self.geo, _warp.wp().vec3i(*self.dims), box, body], self.device,
            )
        return box, _Cull(self, body, int(threshold1 is not None), int(threshold2 is not None), skip)

    def segments(self, stride=1):
        """Work rows per grid line (``pair_line``): runs of about ``SEGMENT_NODES`` nodes on the
        device types that list it, else 1 (the whole line)."""
        per = SEGMENT_NODES.get(self.device.type)
        if not per:
            return 1
        return max(1, -(-(-(-self.dims[2] // stride)) // per))

    def line_count(self, box, stride=1, segs=1):
        """Threads (work rows) per item: the exact maximum on the CPU, the whole grid on CUDA
        (no host sync)."""
        if box.device.type == "cpu":
            if box.shape[0] == 0:
                return 1
            b = box.numpy()
            ni = np.maximum((b[:, 1] - b[:, 0] + stride - 1) // stride, 0)
            nj = np.maximum((b[:, 3] - b[:, 2] + stride - 1) // stride, 0)
            return max(int((ni * nj).max()), 1) * segs
        return -(-self.dims[0] // stride) * -(-self.dims[1] // stride) * segs


class _Cull:
    """Where the kernels may skip work: per-item body boxes of the posed operands (clip each
    grid line to them; ``body`` is (2, B, 6)) and a value above which operand 1 makes the
    integrand negligible."""

    def __init__(self, pair, body=None, cull1=0, cull2=0, skip=float("inf")):
        self.body = body if body is not None else _constant("body", (2, 1, 6), 0.0, pair.device, pair.dtype)
        self.cull1, self.cull2 = int(cull1), int(cull2)
        self.skip = min(float(skip), 1e30)

    def args(self):
        return [self.body, self.cull1, self.cull2]


class _Integrate(torch.autograd.Function):
    """Value and pose gradient in one pass; backward rescales them and launches the phi adjoint."""

    @staticmethod
    def forward(ctx, rows1, rows2, qf1, qf2, pair, box, cull, mode, sharpness, scale, pre=None):
        ctx.save_for_backward(box)
        ctx.pair, ctx.cull, ctx.mode, ctx.sharpness, ctx.scale = pair, cull, mode, sharpness, scale
        if pre is not None:  # value and pose gradients already computed (contact's exact pass)
            value, ctx.g1, ctx.g2 = pre
            return value
        wp = _warp.wp()
        K = _warp.kernels()
        B = pair.B
        want1 = qf1 is not None and ctx.needs_input_grad[2]
        want2 = qf2 is not None and ctx.needs_input_grad[3]
        want_pose = want1 or want2
        segs = pair.segments()
        lines = pair.line_count(box, 1, segs)
        # every work row of each item's box is written by the kernel (zeros where clipped away)
        partial = torch.empty((B, lines, 25 if want_pose else 1), device=pair.device, dtype=pair.dtype)
        if B > 0:
            _warp.launch(
                K.integrate_pair_kernel,
                (B, lines),
                [
                    *pair.operand(1), *pair.operand(2), pair.geo, wp.vec3i(*pair.dims), box, segs, *cull.args(),
                    int(mode), _warp.scalar(sharpness, pair.dtype), _warp.scalar(cull.skip, pair.dtype),
                    int(want_pose), partial,
                ],
                pair.device,
            )
        grads = [(qf1.detach(), pair.pose1, 1) if want1 else None, (qf2.detach(), pair.pose2, 13) if want2 else None]
        value, ctx.g1, ctx.g2 = _sum_lines(partial, box, segs, 0, grads, pair.grid.dim == 3, scale, pair.dtype,
                                           pair.device)
        return value

    @staticmethod
    def backward(ctx, grad_value):
        wp = _warp.wp()
        K = _warp.kernels()
        (box,) = ctx.saved_tensors
        pair = ctx.pair
        grad_value = grad_value.contiguous()
        want1, want2 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_rows1 = grad_rows2 = None
        if (want1 or want2) and pair.B > 0:
            g1 = torch.zeros_like(pair.rows1) if want1 else pair.rows1.new_zeros((1, 1))
            g2 = torch.zeros_like(pair.rows2) if want2 else pair.rows2.new_zeros((1, 1))
            gv = (grad_value * ctx.scale).to(pair.dtype).contiguous()
            segs = pair.segments()
            _warp.launch(
                K.integrate_pair_backward_kernel,
                (pair.B, pair.line_count(box, 1, segs)),
                [
                    *pair.operand(1), *pair.operand(2), pair.geo, wp.vec3i(*pair.dims), box, segs, *ctx.cull.args(),
                    int(ctx.mode), _warp.scalar(ctx.sharpness, pair.dtype), _warp.scalar(ctx.cull.skip, pair.dtype),
                    gv, int(want1), int(want2), g1, g2,
                ],
                pair.device,
            )
            grad_rows1 = g1 if want1 else None
            grad_rows2 = g2 if want2 else None
        gp1 = grad_value[:, None] * ctx.g1 if ctx.g1 is not None and ctx.needs_input_grad[2] else None
        gp2 = grad_value[:, None] * ctx.g2 if ctx.g2 is not None and ctx.needs_input_grad[3] else None
        return grad_rows1, grad_rows2, gp1, gp2, None, None, None, None, None, None, None


def _integral(mode, phi1, phi2, grid, sharpness, q1, q2, names):
    a = _check_sharpness(sharpness, grid)
    pair = _Pair(phi1, phi2, grid, q1, q2, names)
    # Cull on the posed operands: where phi_i' >= delta its sigmoid factor is < CULL_EPS.
    # (Not on a posed goal region: its factor sigmoid(a phi_goal) is ~1 outside it.)
    delta = _CULL_Z / a
    thr1 = delta if q1 is not None else None
    thr2 = delta if q2 is not None and mode == 0 else None
    box, cull = pair.cull(thr1, thr2, skip=delta if q1 is not None or q2 is not None else float("inf"))
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.q1, pair.q2, pair, box, cull, mode, a, grid.cell_volume)
    pair.check()
    return value if value.shape == pair.batch else value.reshape(pair.batch)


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
    is almost everywhere; at ties the smallest node index among the minima is taken). The
    search runs in Warp without gradients; on the fused path a stride-4 pass gives an
    upper bound U and the exact pass then visits only the box where both
    ``phi_i' <= U`` can hold. The exact pass's reduction kernel also evaluates the
    value and the pose gradients at x*; gradients to ``phi1``/``phi2`` come from the
    adjoint launch of :func:`collision` over the one-node box. Differentiable in
    ``phi1``, ``phi2``, ``q1``, ``q2``.

    Args:
        phi1, phi2: ``(*B, *grid.shape)`` SDFs [m].
        q1, q2: optional poses ``(*B, 3|7)``.
    Returns:
        ``(*B,)`` [m].
    """
    pair = _Pair(phi1, phi2, grid, q1, q2, ("phi1", "phi2"))
    box, cull = pair.full_box(), _Cull(pair)
    if q1 is not None or q2 is not None:
        # stride-4 pass: an upper bound U (+ rounding slack), and the box where both can be <= U
        box, cull = _min_bound(pair, box, stride=4)
    pre, node_box = _min_node(pair, box, cull)
    value = _Integrate.apply(pair.rows1, pair.rows2, pair.q1, pair.q2, pair, node_box, _Cull(pair), 2, 1.0, 1.0, pre)
    pair.check()
    return value if value.shape == pair.batch else value.reshape(pair.batch)


def _min_rows(pair, box, cull, stride, segs):
    """Per work row of box (every stride-th node), the min of |phi1'| + |phi2'| and its node."""
    lines = pair.line_count(box, stride, segs)
    line_min = torch.empty((pair.B, lines), device=pair.device, dtype=pair.dtype)  # every box row is written
    line_arg = torch.empty((pair.B, lines), device=pair.device, dtype=torch.int32)
    _warp.launch(
        _warp.kernels().min_pair_kernel,
        (pair.B, lines),
        [*pair.operand(1), *pair.operand(2), pair.geo, _warp.wp().vec3i(*pair.dims), box, segs, *cull.args(),
         int(stride), line_min, line_arg],
        pair.device,
    )
    return line_min, line_arg


def _min_bound(pair, box, stride):
    """Contact's coarse pass: the bound U over every stride-th node of box and the (box, cull)
    where posed operands can be <= U, in two launches (``min_pair_kernel``, ``min_bound_kernel``)."""
    out = torch.empty((pair.B, 6), device=pair.device, dtype=torch.int32)
    body = torch.empty((2, pair.B, 6), device=pair.device, dtype=pair.dtype)
    if pair.B == 0:
        return out, _Cull(pair)
    segs = pair.segments(stride)
    line_min, line_arg = _min_rows(pair, box, _Cull(pair), stride, segs)
    args = []
    for which in (1, 2):
        posed = pair.operand(which)[3]
        args += [*pair.support(which, bool(posed)), posed]
    slack = 1e-5 * max(pair.grid.spacing)
    _warp.launch(
        _warp.kernels().min_bound_kernel, pair.B,
        [line_min, line_arg, box, int(stride), segs, _warp.scalar(slack, pair.dtype), _warp.scalar(1e-6, pair.dtype),
         *args, pair.geo, _warp.wp().vec3i(*pair.dims), out, body],
        pair.device, tiled=True,
    )
    return out, _Cull(pair, body, pair.operand(1)[3], pair.operand(2)[3])


def _min_node(pair, box, cull):
    """Contact's exact pass over box: ((value, dq1, dq2), node box of the argmin) per item, in two
    launches (``min_pair_kernel``, ``min_node_kernel``); dq_i is None for an unposed operand."""
    node_box = torch.empty((pair.B, 6), device=pair.device, dtype=torch.int32)
    value = torch.empty(pair.B, device=pair.device, dtype=pair.dtype)
    dqs, args = [], []
    for q, pose in ((pair.q1, pair.pose1), (pair.q2, pair.pose2)):
        if q is None:
            dqs.append(None)
            args += [_constant("q", (1, 7), 0.0, pair.device, pair.dtype), 0]
        else:
            dqs.append(torch.empty_like(q))
            args += [q.detach(), 1]
    if pair.B:
        segs = pair.segments()
        line_min, line_arg = _min_rows(pair, box, cull, 1, segs)
        dummy = _constant("dq", (1, 7), 0.0, pair.device, pair.dtype)
        _warp.launch(
            _warp.kernels().min_node_kernel, pair.B,
            [line_min, line_arg, box, segs, *pair.operand(1), *pair.operand(2), pair.geo,
             _warp.wp().vec3i(*pair.dims), *args, int(pair.grid.dim == 3), node_box, value,
             dqs[0] if dqs[0] is not None else dummy, dqs[1] if dqs[1] is not None else dummy],
            pair.device, tiled=True,
        )
    return (value, dqs[0], dqs[1]), node_box
