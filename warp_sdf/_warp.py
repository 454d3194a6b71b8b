"""Lazy Warp initialisation and the torch <-> Warp glue used by the ops.

Warp is imported on first use (so ``import warp_sdf`` stays light) and the
kernel module is loaded once. Torch tensors are handed to kernels as views
(``wp.from_torch`` on a detached tensor: no copy, and no double-counted
gradient on autograd leaves); CUDA launches go on torch's current stream.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["wp", "kernels", "arr", "launch", "geo_array", "geo_values", "scalar", "wp_device"]


@functools.lru_cache(maxsize=None)
def _wp_device_cached(device: str):
    return wp().device_from_torch(device)


@functools.lru_cache(maxsize=None)
def wp():
    import warp

    warp.config.quiet = True
    warp.init()
    return warp


@functools.lru_cache(maxsize=None)
def kernels():
    wp()
    from warp_sdf.kernels import sdf_ops

    return sdf_ops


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
    per launch costs more than the launch)."""
    ts = torch.cuda.current_stream(device)
    key = (ts.device_index, ts.cuda_stream)
    s = _STREAMS.get(key)
    if s is None:
        s = _STREAMS[key] = wp().stream_from_torch(ts)
    return s


def launch(kernel, dim, inputs, device: torch.device):
    """Launch on the Warp device matching ``device``; on CUDA, on torch's current stream.

    Generic kernels run as their concrete float32 / float64 overload (picked by
    the first floating-point tensor argument), and torch tensors are passed as
    raw array descriptors (``from_torch(return_ctype=True)``): no wp.array
    objects and no type inference per launch, which dominate small launches.
    """
    w = wp()
    K = kernels()
    scalar = None
    args = []
    for v in inputs:
        if isinstance(v, torch.Tensor):
            if scalar is None and v.is_floating_point():
                scalar = w.float64 if v.dtype == torch.float64 else w.float32
            args.append(w.from_torch(v.detach(), return_ctype=True))
        else:
            args.append(v)
    concrete = K.OVERLOADS.get((kernel.key, scalar), kernel)
    if device.type == "cuda":
        w.launch(concrete, dim=dim, inputs=args, device=wp_device(device), stream=_stream(device))
    else:
        w.launch(concrete, dim=dim, inputs=args, device="cpu")


@functools.lru_cache(maxsize=64)
def _geo_cached(geo: tuple, dtype: torch.dtype, device: str) -> torch.Tensor:
    return torch.tensor(geo, dtype=dtype, device=device)


def geo_array(geo, like: torch.Tensor) -> torch.Tensor:
    """``[lo0, lo1, lo2, h0, h1, h2]`` as a (cached) tensor with the dtype and device of ``like``."""
    return _geo_cached(tuple(float(v) for v in geo), like.dtype, str(like.device))


def geo_values(geo: torch.Tensor) -> list[float]:
    return [float(v) for v in geo.tolist()]
