"""What every op does to its inputs before a launch: validation, flattening to rows, poses.

Shared by :mod:`warp_sdf._transform`, :mod:`warp_sdf._sample` and
:mod:`warp_sdf._functionals` (internal; the public ops are re-exported by
:mod:`warp_sdf.ops`). Validation raises ``TypeError`` / ``ValueError`` naming the argument.
Poses become ``world_T_body`` rows in one Warp launch that also checks their values
(:func:`pose_rows`); the check's flags are read late (:class:`PoseCheck`) so that an op can
queue its kernels first, or not at all when the caller opts out (``validate=False``).
Per-line pose sums become ``dF/dq`` in :func:`sum_lines`. The tensors the kernels only read
(placeholders, full-grid boxes, data derived from an SDF) are cached here.
"""

from __future__ import annotations

import math
import threading
import weakref

import torch

from warp_sdf import _warp
from warp_sdf.grid import Grid

__all__ = [
    "PoseCheck",
    "SlotRing",
    "broadcast_batches",
    "cached_tensors",
    "check_grid",
    "check_pose",
    "check_same_device",
    "check_sdf",
    "check_sharpness",
    "check_tensor",
    "constant",
    "derived",
    "flat_poses",
    "full_box",
    "internal_layout",
    "leading_shape",
    "pose_rows",
    "raise_pose_flags",
    "rows_and_index",
    "sum_lines",
]


# ============================================================================ validation and layout
def check_tensor(t, name):
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")


def check_sdf(grid, phi, name):
    """``grid.check_sdf`` plus the kernels' dtypes: float32 or float64 (a float16 or bfloat16
    SDF would otherwise reach a kernel overload that does not exist, or be misread)."""
    grid.check_sdf(phi, name)
    if phi.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {phi.dtype}")


def check_grid(grid):
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a warp_sdf.Grid, got {type(grid).__name__}")


def check_same_device(**tensors):
    devs = {name: t.device for name, t in tensors.items() if t is not None}
    if len(set(devs.values())) > 1:
        desc = ", ".join(f"{n} on {d}" for n, d in devs.items())
        raise ValueError(f"all tensors must be on one device, got {desc}")


def check_pose(q, grid, name):
    """Type and shape of a pose tensor (values are checked by ``pose_matrix_kernel``)."""
    check_tensor(q, name)
    size = grid.pose_size()
    if q.dim() == 0 or q.shape[-1] != size:
        kind = "SE(2) [x, y, theta]" if grid.dim == 2 else "SE(3) [x, y, z, qx, qy, qz, qw]"
        raise ValueError(
            f"{name} must have a last dimension of {size} ({kind}) on a {grid.dim}D grid, got shape {tuple(q.shape)}"
        )


def raise_pose_flags(flags, names):
    """Raise for the validation bits that pose_matrix_kernel set (a list of ints, per name)."""
    for name, bits in zip(names, flags):
        if bits & 1:
            raise ValueError(f"{name} contains NaN or infinite values")
        if bits & 2:
            raise ValueError(f"{name} has a zero quaternion (its last four entries have norm 0)")


def check_sharpness(sharpness, grid):
    if sharpness is None:
        return 4.0 / min(grid.spacing)
    try:
        a = float(sharpness)
    except (TypeError, ValueError):
        raise TypeError(f"sharpness must be a positive number, got {sharpness!r}") from None
    if not math.isfinite(a) or a <= 0.0:
        raise ValueError(f"sharpness must be positive and finite, got {sharpness!r}")
    return a


def broadcast_batches(**shapes):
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


def leading_shape(t, trailing):
    return tuple(t.shape[: t.dim() - trailing])


_INDEX_CACHE: dict = {}


def rows_and_index(phi, grid, batch_shape):
    """phi (*Bphi, *grid) -> rows (R, N) and, for each broadcast batch item, its row index (B,) int32."""
    bphi = leading_shape(phi, grid.dim)
    rows = phi.reshape(-1, grid.node_count)
    key = (bphi, tuple(batch_shape), str(phi.device))
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        idx = torch.arange(rows.shape[0], device=phi.device, dtype=torch.int32).reshape(bphi)
        idx = idx.expand(batch_shape).reshape(-1).contiguous()
        _warp.keep(_INDEX_CACHE, key, idx, phi.device, _CACHE_LIMIT)
    return rows, idx


_CACHE_LIMIT = 256  # entries per cache; a full cache starts again (its entries are small; :func:`_warp.keep`)


def cached_tensors() -> list:
    """Every tensor the ops' caches hold now (index rows, constants, grid geometry, data derived from SDFs): a
    CUDA graph keeps this list for its life, so that no cache frees memory its kernels address while it can be
    replayed (:func:`warp_sdf._warp.capturing`)."""
    out = list(_INDEX_CACHE.values()) + list(_CONSTANTS.values()) + list(_warp._GEO.values())
    for _, _, value in list(_DERIVED.values()):
        out.extend(v for v in (value if isinstance(value, (tuple, list)) else (value,)) if isinstance(v, torch.Tensor))
    return out


def flat_poses(q, dtype, batch, size):
    """(*Bq, P) -> (B, P) contiguous in dtype; differentiable (expand / reshape). A pose that
    already has the broadcast shape, dtype and layout is used as it is (no autograd nodes)."""
    if q.dtype == dtype and q.shape == (*batch, size) and q.is_contiguous():
        return q if q.dim() == 2 else q.reshape(-1, size)
    return q.to(dtype).expand(*batch, size).reshape(-1, size).contiguous()


def pose_rows(grid, names, *qs, validate=True):
    """world_T_body rows (B, 12) of one or two flat pose tensors (B, P), in one Warp launch
    and with no autograd (gradients go through ``sum_lines_kernel``), and the
    :class:`PoseCheck` of their values: the same launch validates the poses (and writes
    identity rows for bad ones, so that later launches stay in bounds); calling the check
    raises for bad values. With ``validate=False`` the flags go to a scratch buffer that is
    never read and the check does nothing (no host sync). Returns ``(rows, check)``."""
    qf = qs[0]
    rows = [torch.empty((q.shape[0], 12), device=q.device, dtype=q.dtype) for q in qs]
    flags = None
    if qf.shape[0]:
        flags = torch.zeros(2, dtype=torch.int32, device=qf.device) if validate else _scratch_flags(qf.device)
        q2 = qs[1] if len(qs) > 1 else qf
        r2 = rows[1] if len(qs) > 1 else rows[0]
        _warp.launch(
            _warp.kernels().pose_matrix_kernel, (len(qs), qf.shape[0]),
            [qf, q2, int(grid.dim == 3), rows[0], r2, flags], qf.device,
        )
    return rows, PoseCheck(flags if validate else None, names)


_SCRATCH_FLAGS: dict = {}


def _scratch_flags(device):
    """A per-device int32 (2,) buffer the pose kernel may set bits in when nobody reads them."""
    key = str(device)
    t = _SCRATCH_FLAGS.get(key)
    if t is None:
        t = _SCRATCH_FLAGS[key] = torch.zeros(2, dtype=torch.int32, device=device)
    return t


class SlotRing:
    """A fixed set of reusable slots (made by ``make``), handed out one pending user at a time:
    :meth:`acquire` gives a free slot, or a fresh one when all are in use (so a slot is never
    shared, whatever the number of pending users or threads); :meth:`release` returns it."""

    def __init__(self, size, make):
        self._make = make
        self._slots = [make() for _ in range(size)]
        self._free = list(range(size))
        self._lock = threading.Lock()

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


class PoseCheck:
    """The validation flags of one pose launch, read as late as possible.

    On CUDA the flags are copied into a pinned host slot and an event is recorded right
    after the pose launch; calling the check waits for that event only, so an op can queue
    its main kernels first and the GPU is never left idle while the host reads the flags
    (a plain ``tolist`` there cost the dense transform ~0.1 ms per call). Ops call it
    before they return, so a bad pose still raises from the call that passed it. The slot
    (pinned flags + event, from a per-device :class:`SlotRing`) is released once read, or
    when the check is dropped unread. On the CPU the flags are read directly."""

    _RING = 64  # pinned slots per device
    _rings: dict = {}
    _lock = threading.Lock()

    def __init__(self, flags, names):
        self.names = names
        self.host, self.event, self._ring, self._slot = flags, None, None, None
        if flags is not None and flags.device.type == "cuda":
            index = flags.device.index if flags.device.index is not None else torch.cuda.current_device()
            ring = PoseCheck._rings.get(index)
            if ring is None:
                with PoseCheck._lock:
                    ring = PoseCheck._rings.get(index)
                    if ring is None:
                        ring = PoseCheck._rings[index] = SlotRing(self._RING, lambda: (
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
        raise_pose_flags(bits, self.names)

    def __del__(self):
        self._release()


def sum_lines(partial, box, segs, value_col, grads, se3, scale, dtype, device):
    """The tiled per-item reduction of ``partial`` (B, L, C) over box lines (``sum_lines_kernel``):
    value (B,) (None when value_col < 0) and, for each (q, pose, column) in ``grads`` (at most
    two; None entries skipped), dF/dq (B, P)."""
    B = partial.shape[0]
    value = torch.empty(B, device=device, dtype=dtype) if value_col >= 0 else constant("v", (1,), 0.0, device, dtype)
    args, outs = [], []
    for g in (list(grads) + [None, None])[:2]:
        if g is None:
            args += [constant("q", (1, 7), 0.0, device, dtype), constant("pose", (1, 12), 0.0, device, dtype), -1]
            outs.append(None)
        else:
            q, pose, col = g
            args += [q, pose, int(col)]
            outs.append(torch.empty_like(q))
    dq = [o if o is not None else constant("dq", (1, 7), 0.0, device, dtype) for o in outs]
    if B:
        _warp.launch(
            _warp.kernels().sum_lines_kernel, B,
            [partial, box, int(segs), int(value_col), *args, int(se3), _warp.scalar(scale, dtype), value, dq[0], dq[1]],
            device, tiled=True,
        )
    return (value if value_col >= 0 else None), outs[0], outs[1]


def internal_layout(grid):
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

# Data derived from an SDF tensor (min profiles, corner quads), reused while that tensor
# object is alive and unmodified (its _version counts in-place writes). Keyed by id() with
# a weak reference that drops the entry when the tensor dies (tensors can't be
# WeakKeyDictionary keys: their == is elementwise).
_DERIVED: dict = {}


def derived(phi, kind, dims, build):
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
    if _warp.capturing(phi.device):  # the capture's own (see _warp.keep)
        return value
    ref = weakref.ref(phi, lambda _, key=key: _DERIVED.pop(key, None))
    _DERIVED[key] = (ref, state, value)
    return value


#: ``transform`` reads corner quads (``make_quads_kernel``) when each float32 SDF row serves at
#: least this many poses, per device type (absent: never): the quads are 4x the SDF, so they

# ============================================================================ cached read-only tensors
_CONSTANTS: dict = {}


def constant(kind, shape, value, device, dtype):
    """A cached read-only tensor filled with ``value`` (placeholders and thresholds the
    kernels only read): one allocation and fill per distinct (shape, value), not per call."""
    key = (kind, tuple(shape), float(value), str(device), dtype)
    t = _CONSTANTS.get(key)
    if t is None:
        t = torch.full(tuple(shape), float(value), device=device, dtype=dtype)
        _warp.keep(_CONSTANTS, key, t, device, _CACHE_LIMIT)
    return t


def full_box(B, dims, device):
    """(B, 6) int32 node box of the whole grid, cached and read-only (the kernels never write it)."""
    key = ("box", B, tuple(dims), str(device), torch.int32)
    t = _CONSTANTS.get(key)
    if t is None:
        row = torch.tensor([[0, dims[0], 0, dims[1], 0, dims[2]]], dtype=torch.int32)
        t = row.expand(B, 6).contiguous().to(device)
        _warp.keep(_CONSTANTS, key, t, device, _CACHE_LIMIT)
    return t
