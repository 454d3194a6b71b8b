"""Push samples for the dynamics job: split by scene, render on the device, baseline representations.

A sample is a pair of consecutive rows (t-l .. t) of one push, read with
``warp_sdf.sim.storage.Dataset.push_pairs`` (which never crosses the jump between
pushes and leaves out samples whose object or pusher is not wholly inside X_h,
counting them). Observations are rendered on the training device from the stored
body-frame SDFs and poses, never stored::

    object  phi1_s = ws.transform(sdf_object, grid, object_pose[s])
    pusher  phi2_s = ws.transform(sdf_pusher, grid, [*pusher_xy[s], 0])

(one batched launch for both objects and all times). The baselines see the same
samples as occupancy grids (the rendered SDF's sign) or as surface point clouds
(a fixed number of points per object and time on the posed footprint polygon, and
on the pusher's circle).

Reading (numpy, on the CPU) runs one batch ahead in a background thread
(:class:`Prefetcher`); rendering and the step run on the device in the main process.
"""

from __future__ import annotations

import queue
import threading
from typing import Callable, Iterable, Iterator

import numpy as np
import torch

import warp_sdf as ws

__all__ = [
    "split_scenes",
    "grid_of",
    "render_push_batch",
    "footprint_points",
    "circle_points",
    "epoch_order",
    "batch_positions",
    "Prefetcher",
    "manifest_sha256",
]


def manifest_sha256(ds) -> str:
    """sha256 of a dataset's manifest.json (what exactly a model was trained or evaluated on)."""
    from pathlib import Path

    from warp_sdf.sim.storage import MANIFEST, sha256_file

    return sha256_file(Path(ds.root) / MANIFEST)


def grid_of(config: dict) -> ws.Grid:
    """The 2D grid X_h of a push dataset's resolved config (``ds.config``)."""
    return ws.Grid(config["grid_lo"], config["grid_hi"], config["grid_shape"])


def split_scenes(scene_ids: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut scenes into train / validation, seeded.

    Args:
        scene_ids: the scene ids present (any order, repeats allowed), e.g. ``pairs.scene_of``.
        val_fraction: share of scenes for validation, in [0, 1); at least one scene
            goes to validation when it is > 0 and there are two scenes or more.
        seed: split seed.
    Returns:
        ``(train_scenes, val_scenes)``: sorted int64 arrays of scene ids.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    scenes = np.unique(np.asarray(scene_ids, dtype=np.int64))
    n_val = int(round(val_fraction * len(scenes)))
    if val_fraction > 0 and n_val == 0 and len(scenes) >= 2:
        n_val = 1
    perm = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED])).permutation(len(scenes))
    val = np.sort(scenes[perm[:n_val]])
    train = np.sort(scenes[perm[n_val:]])
    return train, val


def footprint_points(footprint: torch.Tensor, count: torch.Tensor, points: int,
                     phase: torch.Tensor | float = 0.5) -> torch.Tensor:
    """Points spread evenly by arc length along each body-frame footprint polygon.

    Point k of a polygon of perimeter L sits at arc length ``(k + phase) / points * L``
    from its first vertex (stratified: a random ``phase`` per sample gives a fresh
    sample of the surface, a fixed one a repeatable sample).

    Args:
        footprint: ``(B, V, 2)`` vertices [m], NaN-padded beyond ``count``.
        count: ``(B,)`` vertices used (>= 3).
        points: M, points per polygon.
        phase: ``(B,)`` or a float in [0, 1).
    Returns:
        ``(B, M, 2)`` [m], body frame.
    """
    B, V, _ = footprint.shape
    dev, dt = footprint.device, footprint.dtype
    count = count.to(dev).long()
    i = torch.arange(V, device=dev)
    used = i[None, :] < count[:, None]
    verts = torch.where(used[..., None], footprint, torch.zeros_like(footprint))
    nxt = torch.where(i[None, :] + 1 < count[:, None], i[None, :] + 1, torch.zeros_like(used, dtype=torch.long))
    ends = torch.gather(verts, 1, nxt[..., None].expand(B, V, 2))
    seg = torch.where(used, (ends - verts).norm(dim=-1), torch.zeros((), device=dev, dtype=dt))
    cum = torch.cumsum(seg, dim=1)  # (B, V): arc length at the end of each edge
    total = cum[:, -1:]
    phase_t = torch.as_tensor(phase, device=dev, dtype=dt)
    phase_t = phase_t.reshape(-1, 1) if phase_t.dim() else phase_t
    s = (torch.arange(points, device=dev, dtype=dt)[None, :] + phase_t) / points * total  # (B, M)
    e = torch.searchsorted(cum.contiguous(), s.contiguous(), right=True).clamp(max=V - 1)
    start = cum.gather(1, e) - seg.gather(1, e)
    frac = ((s - start) / seg.gather(1, e).clamp_min(1e-12)).clamp(0, 1)[..., None]
    a = verts.gather(1, e[..., None].expand(B, points, 2))
    b = ends.gather(1, e[..., None].expand(B, points, 2))
    return a + frac * (b - a)


def circle_points(radius: torch.Tensor, points: int, phase: torch.Tensor | float = 0.5) -> torch.Tensor:
    """``(B, M, 2)`` points evenly spaced on circles of ``radius`` ``(B,)`` [m] about the origin."""
    phase_t = torch.as_tensor(phase, device=radius.device, dtype=radius.dtype)
    phase_t = phase_t.reshape(-1, 1) if phase_t.dim() else phase_t
    ang = (torch.arange(points, device=radius.device, dtype=radius.dtype)[None, :] + phase_t) * (2 * torch.pi / points)
    return radius[:, None, None] * torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)


def _pose_points(points_body: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``(B, M, 2)`` body points and ``(B, T, 3)`` SE(2) poses -> ``(B, T, M, 2)`` world points."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    x, y = points_body[:, None, :, 0], points_body[:, None, :, 1]
    wx = c[..., None] * x - s[..., None] * y + pose[..., 0:1]
    wy = s[..., None] * x + c[..., None] * y + pose[..., 1:2]
    return torch.stack([wx, wy], dim=-1)


def render_push_batch(batch: dict[str, np.ndarray], grid: ws.Grid, device: torch.device | str,
                      representations: Iterable[str] = ("sdf",), point_count: int = 128,
                      generator: torch.Generator | None = None,
                      model_grid: ws.Grid | None = None) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Render a batch of push samples on ``device``.

    Args:
        batch: ``pairs.read(indices)`` (object_pose ``(B, l+1, 3)``, pusher_xy ``(B, l+1, 2)``, ...).
        grid: X_h.
        device: where to render.
        representations: any of ``"sdf"``, ``"occupancy"``, ``"points"``; the object's
            SDF at t-1 (``object_sdf``) is always rendered, since the identity row and
            the flow form need it.
        point_count: M, points per object and time for ``"points"``.
        generator: a CPU generator for the points' random phases (training); None for
            the fixed phase 0.5 (evaluation, repeatable).
        model_grid: render the SDFs on this grid instead (the body-frame SDFs resampled to
            it first, :func:`warp_sdf.resample`); None: on ``grid``.
    Returns:
        ``(inputs, target, contact)``: ``inputs`` holds ``object_sdf`` ``(B, l, H, W)``,
        ``pusher_sdf`` ``(B, l+1, H, W)``, and as asked ``object_occupancy``,
        ``pusher_occupancy`` (same shapes, 1 inside), ``object_points`` ``(B, l, M, 2)``,
        ``pusher_points`` ``(B, l+1, M, 2)`` [m]; ``target`` is the object's SDF at t
        ``(B, H, W)`` [m]; ``contact`` ``(B,)`` bool.
    """
    reps = set(representations)
    dev = torch.device(device)
    f32 = dict(device=dev, dtype=torch.float32)
    sdf_obj = torch.as_tensor(batch["sdf_object"]).to(**f32, non_blocking=True)
    sdf_pus = torch.as_tensor(batch["sdf_pusher"]).to(**f32, non_blocking=True)
    if model_grid is not None and model_grid != grid:
        sdf_obj, sdf_pus = ws.resample(sdf_obj, grid, model_grid), ws.resample(sdf_pus, grid, model_grid)
        grid = model_grid
    q_obj = torch.as_tensor(batch["object_pose"]).to(**f32)  # (B, T, 3), T = l + 1
    pxy = torch.as_tensor(batch["pusher_xy"]).to(**f32)
    q_pus = torch.cat([pxy, torch.zeros_like(pxy[..., :1])], dim=-1)
    B, T = q_obj.shape[:2]
    # one launch: (B, 2, 1, H, W) SDFs x (B, 2, T, 3) poses -> (B, 2, T, H, W)
    phi = torch.stack([sdf_obj, sdf_pus], dim=1).unsqueeze(2)
    posed = ws.transform(phi, grid, torch.stack([q_obj, q_pus], dim=1))
    obj, pus = posed[:, 0], posed[:, 1]
    inputs = {"object_sdf": obj[:, :-1], "pusher_sdf": pus}
    if "occupancy" in reps:
        inputs["object_occupancy"] = (obj[:, :-1] < 0).float()
        inputs["pusher_occupancy"] = (pus < 0).float()
    if "points" in reps:
        if generator is None:
            ph_o = ph_p = 0.5
        else:
            ph = torch.rand(2, B, generator=generator).to(dev)
            ph_o, ph_p = ph[0], ph[1]
        fp = torch.as_tensor(batch["footprint"]).to(**f32)
        body = footprint_points(fp, torch.as_tensor(batch["footprint_count"]), point_count, ph_o)
        inputs["object_points"] = _pose_points(body, q_obj[:, :-1])
        circ = circle_points(torch.as_tensor(batch["pusher_radius"]).to(**f32), point_count, ph_p)
        inputs["pusher_points"] = circ[:, None] + pxy[:, :, None, :]
    contact = torch.as_tensor(batch["contact"]).to(dev)
    return inputs, obj[:, -1], contact


def epoch_order(pairs, epoch: int, seed: int) -> np.ndarray:
    """The training order of one epoch: a permutation of ``range(len(pairs))``.

    Shuffled in blocks of shards (``pairs.shard_block_permutation``), so a pass reads
    every shard about once however large the dataset; seeded by (seed, epoch).
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), 0xE90C]))
    return pairs.shard_block_permutation(rng)


def batch_positions(step: int, batch_size: int, n: int) -> list[tuple[int, np.ndarray]]:
    """Where global batch ``step`` lies in the stream of epochs: ``[(epoch, positions)]``.

    The training stream is epoch 0's order, then epoch 1's, ...; batch ``step`` is
    items ``[step * batch_size, (step + 1) * batch_size)`` of it (it may straddle two
    epochs). A function of the step alone, so a resumed run reads exactly the batches
    an uninterrupted one would.
    """
    start = step * batch_size
    out = []
    while batch_size > 0:
        epoch, pos = divmod(start, n)
        take = min(batch_size, n - pos)
        out.append((epoch, np.arange(pos, pos + take)))
        start += take
        batch_size -= take
    return out


class Prefetcher:
    """Runs ``read(item)`` for each item of ``items`` in a background thread, ``depth`` ahead.

    The numpy reads (shard decode, gathers) release the GIL for most of their time,
    so they overlap the device work of the main thread. Iterate to get results in
    order; exceptions in the reader are raised in the consumer. ``close()`` stops it.
    """

    _END = object()

    def __init__(self, read: Callable, items: Iterable, depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._read, self._items = read, iter(items)
        self._thread = threading.Thread(target=self._run, daemon=True, name="warp-sdf-prefetch")
        self._thread.start()

    def _run(self):
        try:
            for item in self._items:
                if self._stop.is_set():
                    return
                out = self._read(item)
                while not self._stop.is_set():
                    try:
                        self._q.put((True, out), timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._q.put((False, e))
            return
        self._q.put((True, self._END))

    def __iter__(self) -> Iterator:
        while True:
            ok, v = self._q.get()
            if not ok:
                raise v
            if v is self._END:
                return
            yield v

    def close(self) -> None:
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._thread.join(timeout=5)
