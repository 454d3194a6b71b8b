"""Lazy Warp initialisation and the torch <-> Warp glue used by the ops.

Warp is imported on first use (so ``import warp_sdf`` stays light) and the
kernel module is loaded once. Torch tensors are handed to kernels as views
(``wp.from_torch`` on a detached tensor: no copy, and no double-counted
gradient on autograd leaves); CUDA launches go on torch's current stream.
"""

from __future__ import annotations

import functools
import threading

import torch

__all__ = ["wp", "kernels", "arr", "launch", "geo_array", "geo_values", "scalar", "wp_device", "capturing", "keep"]


@functools.lru_cache(maxsize=None)
def _wp_device_cached(device: str):
    return wp().device_from_torch(device)


@functools.lru_cache(maxsize=None)
def wp():
    """The ``warp`` module, initialised quietly (:func:`warp_sdf._quiet.init_warp`: no banner or
    module-load lines unless ``WARP_SDF_VERBOSE`` is set)."""
    from warp_sdf._quiet import init_warp

    return init_warp()


@functools.lru_cache(maxsize=None)
def kernels():
    """The :mod:`warp_sdf.kernels` package (importing it declares every kernel's overloads)."""
    wp()
    import warp_sdf.kernels

    return warp_sdf.kernels


def arr(t: torch.Tensor):
    """A Warp view of a torch tensor (detached: gradients are wired by our autograd.Functions)."""
    return wp().from_torch(t.detach())


def scalar(x: float, dtype: torch.dtype):
    w = wp()
    return w.float64(x) if dtype == torch.float64 else w.float32(x)


def wp_device(device: torch.device):
    return _wp_device_cached(str(device))


_STREAMS: dict = {}


def _stream(device: torch.device):
    """The Warp stream wrapping torch's current CUDA stream (wrappers are cached: making one
    per launch costs more than the launch). Looked up by torch's raw current-stream pointer,
    which is several microseconds cheaper than ``torch.cuda.current_stream``."""
    global _RAW_STREAM
    index = device.index if device.index is not None else torch.cuda.current_device()
    raw = None
    if _RAW_STREAM is not None:
        try:
            raw = _RAW_STREAM(index)
        except Exception:  # a torch without the private helper's signature: the public API
            _RAW_STREAM = None
    if raw is None:
        raw = torch.cuda.current_stream(index).cuda_stream
    key = (index, raw)
    s = _STREAMS.get(key)
    if s is None:
        ts = torch.cuda.current_stream(index)
        s = _STREAMS[key] = wp().stream_from_torch(ts)
    return s


_RAW_STREAM = getattr(torch._C, "_cuda_getCurrentRawStream", None)


# (concrete kernel, device, per-argument dtype and rank) -> a recorded warp Launch
_LAUNCHES: dict = {}
_LAUNCH_LOCK = threading.Lock()  # a recorded Launch is shared: set its parameters and launch atomically


@functools.lru_cache(maxsize=None)
def _scalar_types() -> frozenset:
    wp()
    from warp._src.types import scalar_types

    return frozenset(scalar_types)


class VecView:
    """A float tensor ``(..., L)`` handed to a kernel as an array of length-L vectors (the last
    dimension folded into the dtype, e.g. ``wp.array2d(dtype=wp.vec4)`` from ``(R, N, 4)``)."""

    __slots__ = ("t",)

    def __init__(self, t: torch.Tensor):
        if t.stride(-1) != 1:
            raise ValueError("a vector view needs a unit stride in the last dimension")
        self.t = t


def _signature(v):
    """What a recorded launch depends on for one argument: dtype and rank of arrays, else the type."""
    if isinstance(v, torch.Tensor):
        return (v.dtype, v.dim())
    if isinstance(v, VecView):
        return ("vec", v.t.dtype, v.t.shape[-1], v.t.dim() - 1)
    if hasattr(v, "dtype") and hasattr(v, "ndim") and hasattr(v, "ptr"):  # a wp.array
        return ("wp.array", v.dtype, v.ndim)
    return type(v)


#: threads per block of the tiled (per-item reduction) kernels on CUDA; on the CPU a block is one thread
TILE_BLOCK = 256


def launch(kernel, dim, inputs, device: torch.device, tiled: bool = False, block_dim: int | None = None):
    """Launch on the Warp device matching ``device``; on CUDA, on torch's current stream.

    Generic kernels run as their concrete float32 / float64 overload (picked by
    the first floating-point tensor argument), and torch tensors are passed as
    raw array descriptors (:func:`_descriptor`, no tensor references kept). The
    first launch of a kernel with a given device and argument signature (dtype
    and rank of every array, type of every other argument) goes through
    ``wp.launch``, which resolves the overload and packs the scalars, and is
    recorded (``record_cmd=True``); later launches with the same signature replay
    that record with the new arguments and dimensions, skipping ``wp.launch``'s
    per-call argument binding, which dominates small launches on the GPU. Replays
    hold a lock, since the record is shared between threads.

    ``tiled``: a block-cooperative kernel (``wp.tile_*``), launched with a trailing
    block dimension of :data:`TILE_BLOCK` threads on CUDA and 1 on the CPU, as
    ``wp.launch_tiled`` does. ``block_dim``: threads per block of a plain kernel on CUDA
    (default Warp's 256; ignored on the CPU).
    """
    w = wp()
    scalar = None
    for v in inputs:
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            scalar = w.float64 if v.dtype == torch.float64 else w.float32
            break
    concrete = kernels().OVERLOADS.get((kernel.key, scalar), kernel)
    cuda = device.type == "cuda"
    block_dim = int(block_dim) if (cuda and block_dim is not None and not tiled) else None
    if tiled:
        block_dim = TILE_BLOCK if cuda else 1
        dim = (*((dim,) if isinstance(dim, int) else tuple(dim)), block_dim)
    key = (concrete, str(device), block_dim, tuple(_signature(v) for v in inputs))
    stream = _stream(device) if cuda else None
    with _LAUNCH_LOCK:
        cmd = _LAUNCHES.get(key)
        if cmd is None:
            args = [_descriptor(v) if isinstance(v, (torch.Tensor, VecView)) else v for v in inputs]
            wdev = wp_device(device) if cuda else "cpu"
            cmd = w.launch(concrete, dim=dim, inputs=args, device=wdev, stream=stream, record_cmd=True,
                           block_dim=block_dim)
            if cmd is None:  # an empty launch records nothing (and launches nothing)
                return
            cmd.wsdf_dim = dim
            cmd.wsdf_last = [
                a if isinstance(v, (torch.Tensor, VecView)) else v if isinstance(v, (int, float)) else None
                for a, v in zip(args, inputs)
            ]
            if len(_LAUNCHES) > 512:
                _LAUNCHES.clear()
            _LAUNCHES[key] = cmd
        else:
            # replay: re-set only what changed since this record's last launch (descriptors are
            # cached per tensor layout, so an unchanged tensor gives the identical object)
            if dim != cmd.wsdf_dim:
                cmd.set_dim(dim)
                cmd.wsdf_dim = dim
            last = cmd.wsdf_last
            scalars = _scalar_types()
            for i, v in enumerate(inputs):
                if isinstance(v, (torch.Tensor, VecView)):
                    d = _descriptor(v)
                    if last[i] is not d:
                        cmd.set_param_at_index_from_ctype(i, d)
                        last[i] = d
                elif isinstance(v, (int, float)):
                    if last[i] != v or type(last[i]) is not type(v):
                        cmd.set_param_at_index_from_ctype(i, v)  # into the recorded ctypes scalar
                        last[i] = v
                elif type(v) in scalars:
                    if last[i] != v.value:
                        cmd.set_param_at_index_from_ctype(i, v.value)  # a Warp scalar (wp.float32(x), ...)
                        last[i] = v.value
                else:
                    cmd.set_param_at_index(i, v)  # vectors, wp.arrays: Warp's own packing
        cmd.launch(stream)


_DESCRIPTORS: dict = {}


def _descriptor(t):
    """Warp's array descriptor of a tensor with a scalar dtype, or of a :class:`VecView` (what
    ``from_torch(return_ctype=True)`` builds, without its dtype lookups and gradient
    handling: the kernels here take plain arrays).

    Descriptors are cached by (address, shape, strides, item size), which is all they
    hold, so a hit is right even when the memory now belongs to another tensor."""
    if isinstance(t, VecView):
        v = t.t
        key = (v.data_ptr(), v.shape[:-1], v.stride()[:-1], v.element_size())
    else:
        key = (t.data_ptr(), t.shape, t.stride(), t.element_size())
    d = _DESCRIPTORS.get(key)
    if d is None:
        size = key[3]
        d = _array_t()(key[0], 0, len(key[1]), key[1], [s * size for s in key[2]])
        if len(_DESCRIPTORS) > 4096:
            _DESCRIPTORS.clear()
        _DESCRIPTORS[key] = d
    return d


@functools.lru_cache(maxsize=None)
def _array_t():
    wp()
    from warp._src.types import array_t

    return array_t


def capturing(device) -> bool:
    """Whether a CUDA graph is being captured on ``device``'s current stream. The ops' caches (here and in
    :mod:`warp_sdf._inputs`) neither take nor drop an entry then: an entry made during a capture lives in the
    graph's memory pool (freed with the graph, while the cache would go on handing it out), and one dropped
    while a graph that read it lives frees memory the graph's kernels still address (wrong replays, illegal
    memory accesses; a graph also keeps :func:`warp_sdf._inputs.cached_tensors` for its life)."""
    dev = device if isinstance(device, torch.device) else torch.device(device)
    return dev.type == "cuda" and torch.cuda.is_current_stream_capturing()


def keep(cache: dict, key, value, device, limit: int) -> None:
    """Put ``value`` in ``cache`` (one of the ops' caches, here and in :mod:`warp_sdf._inputs`), which starts
    again when it holds ``limit`` entries; nothing is put or dropped while a CUDA graph is being captured
    (:func:`capturing`: the value is then the capture's own)."""
    if capturing(device):
        return
    if len(cache) >= limit:
        cache.clear()
    cache[key] = value


_GEO: dict = {}
_GEO_LIMIT = 64


def _geo_cached(geo: tuple, dtype: torch.dtype, device: str) -> torch.Tensor:
    key = (geo, dtype, device)
    t = _GEO.get(key)
    if t is None:
        t = torch.tensor(geo, dtype=dtype, device=device)
        keep(_GEO, key, t, device, _GEO_LIMIT)
    return t


def geo_array(geo, like: torch.Tensor) -> torch.Tensor:
    """``[lo0, lo1, lo2, h0, h1, h2]``, then the spacing ratios ``h_c / h_a`` (9, row-major in
    (a, c)) and ``1 / h_a`` (3), as a (cached) tensor with the dtype and device of ``like``:
    the kernels' grid geometry (:mod:`warp_sdf.kernels`), the ratios computed once here rather
    than divided per thread."""
    lo_h = tuple(float(v) for v in geo)[:6]
    h = lo_h[3:]
    full = lo_h + tuple(h[c] / h[a] for a in range(3) for c in range(3)) + tuple(1.0 / v for v in h)
    return _geo_cached(full, like.dtype, str(like.device))


def geo_values(geo: torch.Tensor) -> list[float]:
    """``[lo0, lo1, lo2, h0, h1, h2]`` of a :func:`geo_array` tensor."""
    return [float(v) for v in geo[:6].tolist()]
