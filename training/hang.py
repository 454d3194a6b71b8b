"""The hang job: the kinematic success model H_hang (paper sec. 5.2, 7.1) and its baselines.

``warp-sdf train hang --data DIR --out RUN [--model sdf|occupancy|pointcloud] [--label success|by_handle]``
through the generic loop (:func:`warp_sdf.training.train.train`).

**Samples.** A sample is one (scene, pose index) of a hang dataset
(``Dataset.hang_samples(split)``): training on the ``train`` split, validation on
``test`` (the splits are the dataset's, so ``val_fraction`` / ``split_seed`` are
not used), evaluation (``warp-sdf eval hang``) on ``eval``. The mug is rendered on
the training device at its stored start pose ``q = (r, R)``, node for node beside
the stored hook SDF, with the frame rule of :mod:`warp_sdf.sim.tasks` (the
centred form: one ``ws.transform`` call for a batch of scenes)::

    phi_mug = ws.transform(sdf_mug, mug_body_grid(lo, hi, shape), mug_centred_pose(q, lo, hi))

which is ``T(q')[sdf_mug]`` on the scene grid with ``q' = (r - R c, R)``. The label
is ``success`` (held after settling, collision-free start) or, where the dataset
stores it, ``by_handle``.

**Class imbalance** (about 5.5 % positives at paper scale): the loss is binary
cross-entropy on the logit with ``pos_weight = negatives / positives`` of the
training labels (``--pos-weight 0``, the default; any other value is used as
given), and batches are drawn uniformly. The weighted loss is that of a balanced
data set, so ``p = sigmoid(logit)`` is the success probability under equal priors
(its odds are the true odds times ``pos_weight``), and ``p >= 0.5`` is the
balanced decision. ``--threshold t`` (default 0.5) is the probability at which
success is predicted in validation and evaluation, stored with the model as
``h_threshold = -log t`` for the planner.

**Augmentation** (``--flip-y``, on by default): hook and mug are both symmetric
about their xz-planes and the scene grid is symmetric about y = 0, so mirroring
a configuration in y (flipping the grid's y axis) gives a configuration with the
same outcome; each training sample is mirrored with probability 1/2.

**H_hang.** ``H_hang = -log p(success) = softplus(-logit) >= 0``: zero for certain
success; ``H_hang <= -log t`` is predicted success. :func:`h_hang` evaluates it
for a batch of mug poses from the body-frame mug SDF and the hook SDF, rendering
through ``ws.transform`` so that ``d H / d q`` reaches every pose (the planner's
restarts in one call).

**Mined poses** (``--mined ROWS.jsonl[,...]``): labelled poses where the planner stopped.
``warp-sdf eval hang-plan --data DIR --split train --check-restarts --json M.json`` plans
each training scene and drop-tests every restart's final pose; its rows (``M.json.scenes.jsonl``)
are extra training samples on the same scenes' SDFs, each repeated ``--mined-repeat``
times in an epoch and mixed into the shard order at random positions. The datagen's poses
are uniform in X; the optimiser's are where the model is most confident, and (measured on 150
training scenes) 72 % of the found ones fall: the model's false positives, which no uniform
sample shows it. Only
the ``train`` split may be mined (the ``test`` split validates, ``eval`` is Table 1's).
``--init CKPT`` starts from a checkpoint's weights (same model spec), to fine-tune on them.

**Baselines** on the same samples: ``occupancy`` (the same CNN on the SDFs' signs)
and ``pointcloud`` (a PointNet on surface points of the mug and hook meshes,
rebuilt from the stored shape parameters, :class:`ScenePoints`).
"""

from __future__ import annotations

import argparse
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

import warp_sdf as ws
from warp_sdf.errors import UsageError
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.data import epoch_order, manifest_sha256
from warp_sdf.training.hang_eval import average_precision, roc_auc, threshold_metrics
from warp_sdf.training.hang_models import HANG_MODEL_KINDS, HANG_REPRESENTATION, build_hang_model
from warp_sdf.training.train import TrainConfig, add_config_arguments, all_reduce_sum, job_config

__all__ = [
    "HangTrainConfig",
    "HangTask",
    "LABELS",
    "ScenePoints",
    "read_mined",
    "MixedHangSamples",
    "open_hang_dataset",
    "manifest_sha256",
    "grid_meta_of",
    "render_hang_batch",
    "render_mug",
    "pose_points",
    "hang_logit",
    "h_hang",
    "h_hang_from_sdfs",
    "h_hang_points",
    "energy",
    "load_hang_model",
    "model_spec",
    "build_from_spec",
    "add_train_arguments",
    "config_from_args",
    "TRAIN_CONFIG",
    "make_task",
    "summary",
]

#: ``--label`` choices
LABELS = ("success", "by_handle")


@dataclass
class HangTrainConfig(TrainConfig):
    """The hang job's config (see :class:`TrainConfig` for the shared fields; ``val_fraction``
    and ``split_seed`` are not used: the dataset's ``test`` split validates).

    Attributes:
        model: ``sdf``, ``occupancy`` or ``pointcloud``.
        label: ``success`` or ``by_handle`` (only where the dataset stores it).
        channels: CNN widths per level (empty: the default (16, 32, 64, 64)).
        hidden: head width (0: the model's default).
        point_count: points per object for the point-cloud model.
        point_feature: PointNet pooled feature width.
        truncation: the sdf model's input is ``tanh(sdf / truncation)`` [m] (0: the
            plain SDF divided by 0.05 m).
        pos_weight: weight of the positives in the BCE loss; 0: negatives / positives
            of the training labels.
        threshold: success is predicted where p >= threshold (validation, evaluation,
            and ``h_threshold = -log threshold`` for the planner).
        flip_y: mirror each training sample in y with probability 1/2.
        mined: comma-separated ``eval hang-plan --check-restarts`` row files on this
            dataset's ``train`` split whose drop-tested poses are added to the training set.
        mined_repeat: each mined pose appears this many times per epoch.
        init: a hang checkpoint whose weights start the run (its model spec must match).
    """

    job: str = "hang"
    model: str = "sdf"
    label: str = "success"
    channels: tuple = ()
    hidden: int = 0
    point_count: int = 256
    point_feature: int = 256
    truncation: float = 0.0
    pos_weight: float = 0.0
    threshold: float = 0.5
    flip_y: bool = True
    mined: str = ""
    mined_repeat: int = 1
    init: str = ""


# ---------------------------------------------------------------------------- data


def open_hang_dataset(root):
    """Open a hang dataset, with one-line errors naming the directory."""
    from warp_sdf.sim.storage import DatasetError, open_dataset

    try:
        ds = open_dataset(root)
    except DatasetError as e:
        raise UsageError(str(e)) from None
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"{root}: not a readable warp-sdf dataset ({e})") from None
    if ds.kind != "hang":
        raise UsageError(f"{root} is a {ds.kind!r} dataset; the hang job needs a hang dataset (warp-sdf datagen hang)")
    return ds


def grid_meta_of(ds) -> dict:
    """What every scene grid of a hang dataset shares: ``{"half_extent" [m], "shape"}`` (the
    grids themselves are centred on each hook's pose region)."""
    task = ds.task
    return {"half_extent": float(task.grid_half_extent), "shape": [int(v) for v in task.grid_shape]}


def read_mined(paths, ds) -> dict:
    """The drop-tested restart poses of ``eval hang-plan --check-restarts`` row files.

    Args:
        paths: row files (``OUT.json.scenes.jsonl``), each from ``--data`` = ``ds`` and
            ``--split train``.
        ds: the hang dataset they were planned on.
    Returns:
        ``{"row" (N,) int64 scene row of the train split, "mug_pose" (N, 7) f32, "success",
        "collision_free", "by_handle" (N,) bool, "files": [{"path", "sha256", "scenes", "poses"}]}``.
    Raises:
        UsageError: a missing or unreadable file, rows of another dataset or split, rows
            without the per-restart drop tests.
    """
    from warp_sdf.planning._runner import read_rows
    from warp_sdf.sim.storage import sha256_file

    rows, poses, labels, files = [], [], {k: [] for k in ("success", "collision_free", "by_handle")}, []
    for path in [Path(p) for p in paths]:
        if not path.is_file():
            raise UsageError(f"--mined: {path} not found (the rows of warp-sdf eval hang-plan --check-restarts, "
                             "OUT.json.scenes.jsonl)")
        n_scenes = n_poses = 0
        for n, row in read_rows(path):
            every = row.get("restarts")
            if not every:
                if "error" in row:
                    continue
                raise UsageError(f"--mined: {path} line {n} has no per-restart drop tests (run eval hang-plan "
                                 "with --check-restarts)")
            st = row.get("settings") or {}
            if st.get("dataset") != ds.manifest["id"] or st.get("split") != "train":
                raise UsageError(f"--mined: {path} line {n} is from split {st.get('split')!r} of dataset "
                                 f"{st.get('dataset') or st.get('data')}; mine the train split of {ds.root} "
                                 f"(dataset {ds.manifest['id']}): eval hang-plan --data {ds.root} --split train "
                                 "--check-restarts")
            q = np.asarray(every["poses"], np.float32).reshape(-1, 7)
            rows.append(np.full(len(q), int(row["index"]), np.int64))
            poses.append(q)
            for k in labels:
                labels[k].append(np.asarray(every[k], bool))
            n_scenes, n_poses = n_scenes + 1, n_poses + len(q)
        files.append({"path": str(path.resolve()), "sha256": sha256_file(path), "scenes": n_scenes, "poses": n_poses})
    if not rows:
        raise UsageError(f"--mined: no drop-tested poses in {', '.join(str(p) for p in paths)}")
    out = {"row": np.concatenate(rows), "mug_pose": np.concatenate(poses), "files": files}
    out.update({k: np.concatenate(v) for k, v in labels.items()})
    return out


class MixedHangSamples:
    """The training split's samples followed by mined poses on its scenes (``--mined``).

    Index ``i < len(base)`` is the base sample ``i``; above it, mined pose
    ``(i - len(base)) % len(mined)`` (each repeated ``repeat`` times). ``read`` returns
    what :meth:`HangSamples.read` returns (``pose_index`` -1 for a mined pose). The
    mined scenes' SDFs are read once and kept in memory.
    """

    def __init__(self, base, mined: dict, repeat: int = 1):
        self.base, self.repeat = base, int(repeat)
        self.n_base, self.n_mined = len(base), len(mined["row"])
        # the first sample of each scene row of the split (HangSamples orders samples by scene)
        first = np.sort(np.unique(base.scene_of, return_index=True)[1])
        rows = mined["row"]
        if rows.min() < 0 or rows.max() >= len(first):
            raise UsageError(f"--mined: scene row {int(rows.max())} is outside the train split's {len(first)} scenes")
        uniq, inv = np.unique(rows, return_inverse=True)
        scenes = base.read(first[uniq])
        self._scene = {k: scenes[k] for k in ("scene", "sdf_mug", "sdf_hook", "grid_lo", "grid_hi")}
        self._inv = inv
        self._mined = {k: mined[k] for k in ("mug_pose", "success", "collision_free", "by_handle")}
        self.has_by_handle = bool(base.has_by_handle)
        self.scene_of = np.concatenate([base.scene_of, np.tile(self._scene["scene"][inv], self.repeat)])

    def __len__(self) -> int:
        return self.n_base + self.repeat * self.n_mined

    def labels(self, label: str) -> np.ndarray:
        """The mined poses' ``label`` over the mixed index's mined part ``(repeat * n_mined,)``."""
        return np.tile(self._mined[label], self.repeat)

    def shard_block_permutation(self, rng) -> np.ndarray:
        """The base order (shard blocks) with the mined indices inserted at uniform positions."""
        order = self.base.shard_block_permutation(rng)
        extra = self.n_base + rng.permutation(self.repeat * self.n_mined)
        at = np.sort(rng.integers(0, len(order) + 1, size=len(extra)))
        return np.insert(order, at, extra)

    def read(self, indices) -> dict:
        idx = np.asarray(indices, np.int64).reshape(-1)
        is_base = idx < self.n_base
        parts = []
        if is_base.any():
            parts.append((np.flatnonzero(is_base), self.base.read(idx[is_base])))
        if (~is_base).any():
            m = (idx[~is_base] - self.n_base) % self.n_mined
            s = self._inv[m]
            d = {"scene": self._scene["scene"][s], "pose_index": np.full(len(m), -1, np.int64),
                 **{k: self._scene[k][s] for k in ("sdf_mug", "sdf_hook", "grid_lo", "grid_hi")},
                 **{k: v[m] for k, v in self._mined.items()}}
            if not self.has_by_handle:
                d.pop("by_handle")
            parts.append((np.flatnonzero(~is_base), d))
        if len(parts) == 1:
            return parts[0][1]
        out = {}
        for k in parts[0][1]:
            v0 = parts[0][1][k]
            a = np.zeros((len(idx), *v0.shape[1:]), v0.dtype)
            for pos, d in parts:
                a[pos] = d[k]
            out[k] = a
        return out


def _body_grid(half_extent: float, shape) -> ws.Grid:
    h = float(half_extent)
    return ws.Grid((-h, -h, -h), (h, h, h), tuple(int(v) for v in shape))


def _quat_rotate(quat: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``(..., M, 3)`` vectors by ``(..., 4)`` quaternions (x, y, z, w; normalised here)."""
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    u, w = quat[..., None, :3], quat[..., None, 3:]
    u = u.expand_as(v)
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def pose_points(points_body: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Body-frame points ``(B, M, 3)`` at world poses ``q`` ``(B, 7)``: ``R p + r`` [m]."""
    return _quat_rotate(q[:, 3:], points_body) + q[:, None, :3]


def render_mug(sdf_mug: torch.Tensor, q: torch.Tensor, grid_lo, grid_hi, shape) -> torch.Tensor:
    """The stored mug SDF at world poses ``q`` on the scene grids, node for node beside the hook.

    Args:
        sdf_mug: ``(B, *shape)`` or ``(*shape)`` body-frame mug SDF as stored [m].
        q: ``(B, 7)`` world poses [x, y, z, qx, qy, qz, qw] (differentiable).
        grid_lo, grid_hi: ``(B, 3)`` or ``(3,)`` scene grid corners [m] (tensors or arrays).
        shape: grid node counts.
    Returns:
        ``(B, *shape)`` [m], the dtype of ``sdf_mug``.
    """
    from warp_sdf.sim.tasks import mug_body_grid, mug_centred_pose

    lo = torch.as_tensor(grid_lo, dtype=q.dtype, device=q.device)
    hi = torch.as_tensor(grid_hi, dtype=q.dtype, device=q.device)
    ext = (hi - lo).reshape(-1, 3)
    if not torch.allclose(ext, ext[:1].expand_as(ext), rtol=0, atol=1e-5):
        raise ValueError("the scene grids of a batch must have the same size (one centred grid renders them)")
    lo0 = lo.reshape(-1, 3)[0].detach().cpu().double().numpy()
    hi0 = hi.reshape(-1, 3)[0].detach().cpu().double().numpy()
    body = mug_body_grid(lo0, hi0, shape)
    return ws.transform(sdf_mug, body, mug_centred_pose(q, lo, hi))


def render_hang_batch(batch: dict, device, representations=("sdf",), point_count: int = 256,
                      generator: torch.Generator | None = None, flip: torch.Tensor | None = None) -> dict:
    """The model inputs of a batch of hang samples, rendered on ``device``.

    Args:
        batch: ``HangSamples.read(indices)`` (``sdf_mug``, ``sdf_hook``, ``mug_pose``,
            ``grid_lo``, ``grid_hi``), plus ``mug_points`` / ``hook_points`` ``(B, K, 3)``
            from :meth:`ScenePoints.batch` for ``"points"``.
        device: where to render.
        representations: any of ``"sdf"`` (also what the occupancy model reads) and ``"points"``.
        point_count: M points per object kept of the K cached (``"points"``).
        generator: CPU generator for a random M of the K points per sample (training);
            None: the first M (evaluation, repeatable).
        flip: ``(B,)`` bool, mirror those samples in y (about the grid centre), or None.
    Returns:
        ``{"mug_sdf", "hook_sdf"}`` ``(B, *shape)`` [m] on the scene grid, and/or
        ``{"mug_points", "hook_points"}`` ``(B, M, 3)`` [m], world coordinates
        relative to the grid centre.
    """
    reps = set(representations)
    dev = torch.device(device)
    f32 = dict(device=dev, dtype=torch.float32)
    q = torch.as_tensor(batch["mug_pose"]).to(**f32)
    lo = torch.as_tensor(batch["grid_lo"]).to(**f32)
    hi = torch.as_tensor(batch["grid_hi"]).to(**f32)
    B = q.shape[0]
    flip_t = None if flip is None else torch.as_tensor(flip, dtype=torch.bool).to(dev)
    out = {}
    if "sdf" in reps:
        sdf_mug = torch.as_tensor(batch["sdf_mug"]).to(**f32, non_blocking=True)
        hook = torch.as_tensor(batch["sdf_hook"]).to(**f32, non_blocking=True)
        mug = render_mug(sdf_mug, q, lo, hi, sdf_mug.shape[1:])
        if flip_t is not None and bool(flip_t.any()):
            sel = flip_t.view(B, *([1] * (mug.dim() - 1)))
            mug = torch.where(sel, mug.flip(-2), mug)
            hook = torch.where(sel, hook.flip(-2), hook)
        out["mug_sdf"], out["hook_sdf"] = mug, hook
    if "points" in reps:
        mp = torch.as_tensor(batch["mug_points"]).to(**f32)
        hp = torch.as_tensor(batch["hook_points"]).to(**f32)
        K = mp.shape[1]
        M = int(point_count)
        if M > K:
            raise ValueError(f"point_count {M} exceeds the {K} cached points per object")
        if generator is None:
            pick_m = pick_h = torch.arange(M, device=dev).expand(B, M)
        else:
            r = torch.rand(2, B, K, generator=generator).argsort(dim=-1)[..., :M].to(dev)
            pick_m, pick_h = r[0], r[1]
        mp = torch.gather(mp, 1, pick_m[..., None].expand(B, M, 3))
        hp = torch.gather(hp, 1, pick_h[..., None].expand(B, M, 3))
        c = 0.5 * (lo + hi)
        mug_pts = pose_points(mp, q) - c[:, None]
        hook_pts = hp - c[:, None]
        if flip_t is not None:
            sign = torch.where(flip_t, -1.0, 1.0).to(**f32)
            scale = torch.stack([torch.ones_like(sign), sign, torch.ones_like(sign)], -1)[:, None]
            mug_pts, hook_pts = mug_pts * scale, hook_pts * scale
        out["mug_points"], out["hook_points"] = mug_pts, hook_pts
    return out


class ScenePoints:
    """Surface points of each scene's mug (body frame) and hook (world frame, inside X_h), cached per scene.

    The meshes are rebuilt from the stored shape parameters (``scene.mug.*``,
    ``scene.hook.*``: :class:`warp_sdf.sim.MugShape` / :class:`~warp_sdf.sim.HookShape`,
    whose meshes the datagen's SDFs come from) and sampled area-uniformly
    (``trimesh.sample.sample_surface``, seeded by the scene id). The hook keeps only
    the points inside its scene grid X_h (what the SDF models see of it). Built on
    first use (a mesh takes about a second on the CPU) and kept in memory.

    Args:
        ds: the hang dataset.
        splits: the splits whose scenes may be asked for.
        count: K, points per object kept per scene.
    """

    def __init__(self, ds, splits, count: int):
        self.ds, self.count = ds, int(count)
        self._rows: dict[int, tuple[str, int]] = {}
        self._tables: dict[str, dict[str, np.ndarray]] = {}
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        for split in splits:
            hs = ds.hang_samples(split)
            sid = hs.scene_of[np.sort(np.unique(hs.scene_of, return_index=True)[1])]
            keys = [k for k in ds.shard_keys(ds.shards[int(hs.shards_of()[0])])
                    if k.startswith(("scene.mug.", "scene.hook.")) or k in ("scene.grid_lo", "scene.grid_hi")]
            self._tables[split] = {k: ds.array(k, split) for k in keys}
            for row, s in enumerate(sid.tolist()):
                self._rows[int(s)] = (split, row)

    def shapes(self, scene: int):
        """The scene's ``(MugShape, HookShape)`` rebuilt from its stored parameters."""
        from warp_sdf.sim.shapes import HookShape, MugShape

        split, row = self._rows[int(scene)]
        t = self._tables[split]
        mug = MugShape(**{k[10:]: float(v[row]) for k, v in t.items() if k.startswith("scene.mug.")})
        hook = HookShape(**{k[11:]: (str(v[row]) if k == "scene.hook.family" else float(v[row]))
                            for k, v in t.items() if k.startswith("scene.hook.")})
        return mug, hook

    def points(self, scene: int) -> tuple[np.ndarray, np.ndarray]:
        """``(mug (K, 3) body frame, hook (K, 3) world frame)`` float32 [m]."""
        scene = int(scene)
        with self._lock:  # one builder at a time: the prefetch thread and validation share the cache
            if scene not in self._cache:
                self._cache[scene] = self._build(scene)
            return self._cache[scene]

    def _build(self, scene: int) -> tuple[np.ndarray, np.ndarray]:
        import trimesh

        mug, hook = self.shapes(scene)
        split, row = self._rows[scene]
        lo, hi = self._tables[split]["scene.grid_lo"][row], self._tables[split]["scene.grid_hi"][row]
        rng = np.random.default_rng(np.random.SeedSequence([scene, 0x90C]))
        pm, _ = trimesh.sample.sample_surface(mug.mesh(), self.count, seed=rng)
        kept = np.zeros((0, 3))
        for _ in range(8):  # the hook's points inside X_h; the post mostly lies outside
            ph, _ = trimesh.sample.sample_surface(hook.mesh(), 4 * self.count, seed=rng)
            kept = np.concatenate([kept, ph[np.all((ph >= lo) & (ph <= hi), axis=1)]])
            if len(kept) >= self.count:
                break
        if len(kept) == 0:
            raise ValueError(f"scene {scene}: no surface point of the hook lies inside its grid X_h")
        if len(kept) < self.count:
            kept = kept[rng.integers(0, len(kept), self.count)]
        return pm.astype(np.float32), kept[: self.count].astype(np.float32)

    def batch(self, scenes) -> dict[str, np.ndarray]:
        """``{"mug_points", "hook_points"}`` ``(B, K, 3)`` for the scene ids ``scenes``."""
        pts = [self.points(s) for s in np.asarray(scenes).tolist()]
        return {"mug_points": np.stack([p[0] for p in pts]), "hook_points": np.stack([p[1] for p in pts])}


# ---------------------------------------------------------------------------- H_hang


def energy(logit: torch.Tensor) -> torch.Tensor:
    """``H_hang = -log sigmoid(logit) = softplus(-logit)`` (stable for any logit), >= 0."""
    return F.softplus(-logit)


def _batch_sdf(phi: torch.Tensor, shape, B: int) -> torch.Tensor:
    if tuple(phi.shape) == tuple(shape):
        return phi.expand(B, *shape)
    if phi.dim() == len(shape) + 1 and tuple(phi.shape[1:]) == tuple(shape) and phi.shape[0] in (1, B):
        return phi.expand(B, *shape)
    raise ValueError(f"an SDF must be {tuple(shape)} or (B, *{tuple(shape)}) with B = {B}, got {tuple(phi.shape)}")


def hang_logit(model: torch.nn.Module, q: torch.Tensor, sdf_mug: torch.Tensor, sdf_hook: torch.Tensor,
               grid: ws.Grid) -> torch.Tensor:
    """The model's logit for mug poses ``q`` (see :func:`h_hang`): ``(B,)``."""
    if getattr(model, "representation", None) not in ("sdf", "occupancy"):
        raise ValueError("h_hang renders SDFs: it needs an SDF or occupancy model (HangCNN); a point-cloud model "
                         "takes points (h_hang_points)")
    if q.dim() != 2 or q.shape[-1] != 7:
        raise ValueError(f"q must be (B, 7) [x, y, z, qx, qy, qz, qw], got {tuple(q.shape)}")
    B = q.shape[0]
    mug = render_mug(_batch_sdf(sdf_mug, grid.shape, B), q, grid.lo, grid.hi, grid.shape)
    hook = _batch_sdf(sdf_hook, grid.shape, B)
    return model({"mug_sdf": mug, "hook_sdf": hook})


def h_hang(model: torch.nn.Module, q: torch.Tensor, sdf_mug: torch.Tensor, sdf_hook: torch.Tensor,
           grid: ws.Grid) -> torch.Tensor:
    """H_hang of a batch of mug poses on one scene, differentiable in the poses.

    ``H_hang(q) = softplus(-s(T(q')[sdf_mug], sdf_hook)) = -log p(success)``, the
    mug rendered with ``ws.transform`` at ``q' = (r - R c, R)`` (the frame rule of
    :mod:`warp_sdf.sim.tasks`), so ``d H / d q`` flows through the transform's
    adjoint for every row at once (the planner's restarts). H = 0 is certain
    success; the checkpoint's ``h_threshold`` (``-log threshold``) is where success
    is predicted. For an occupancy model H is piecewise constant in q (gradient 0).

    Args:
        model: a :class:`~warp_sdf.training.hang_models.HangCNN` (``load_hang_model``);
            its parameters are not changed.
        q: ``(B, 7)`` world poses of the mug [x, y, z, qx, qy, qz, qw] (quaternions
            need not be unit; ``ws.transform`` normalises them).
        sdf_mug: the mug's stored body-frame SDF ``(*grid.shape)`` or ``(B, *grid.shape)``
            (``scene.sdf_mug``, on the grid centred at the origin) [m].
        sdf_hook: the hook's SDF on the scene grid ``(*grid.shape)`` or ``(B, ...)`` [m].
        grid: the scene grid X_h (``ws.Grid(scene.grid_lo, scene.grid_hi, shape)``).
    Returns:
        ``(B,)`` H_hang >= 0 [nats], in the dtype of the model's output.
    """
    return energy(hang_logit(model, q, sdf_mug, sdf_hook, grid))


def h_hang_from_sdfs(model: torch.nn.Module, phi_mug: torch.Tensor, phi_hook: torch.Tensor) -> torch.Tensor:
    """H_hang from SDFs already posed on the scene grid: ``(B, *shape)`` each [m] -> ``(B,)``."""
    return energy(model({"mug_sdf": phi_mug, "hook_sdf": phi_hook}))


def h_hang_points(model: torch.nn.Module, q: torch.Tensor, mug_points: torch.Tensor, hook_points: torch.Tensor,
                  grid: ws.Grid) -> torch.Tensor:
    """H_hang of a point-cloud model (:class:`~warp_sdf.training.hang_models.HangPointNet`).

    Args:
        q: ``(B, 7)`` mug world poses.
        mug_points: ``(M, 3)`` or ``(B, M, 3)`` body-frame mug surface points [m].
        hook_points: ``(M, 3)`` or ``(B, M, 3)`` world-frame hook points inside X_h [m].
        grid: the scene grid X_h.
    Returns:
        ``(B,)``.
    """
    B = q.shape[0]
    mp = mug_points.expand(B, *mug_points.shape[-2:])
    hp = hook_points.expand(B, *hook_points.shape[-2:])
    c = torch.tensor([(a + b) / 2 for a, b in zip(grid.lo, grid.hi)], dtype=q.dtype, device=q.device)
    return energy(model({"mug_points": pose_points(mp, q) - c, "hook_points": hp - c}))


# ---------------------------------------------------------------------------- model spec


def model_spec(config: HangTrainConfig, grid_meta: dict, pos_weight: float | None = None) -> dict:
    """What :func:`load_hang_model` and the planner need: kind, sizes, grid, label, threshold."""
    return {"kind": config.model, "representation": HANG_REPRESENTATION[config.model],
            "channels": list(config.channels), "hidden": int(config.hidden), "point_count": int(config.point_count),
            "point_feature": int(config.point_feature), "truncation": float(config.truncation),
            "grid": dict(grid_meta), "label": config.label,
            "threshold": float(config.threshold), "h_threshold": -math.log(float(config.threshold)),
            "pos_weight": pos_weight, "energy": "H_hang = softplus(-logit) = -log p(success)"}


#: what a spec field means where a checkpoint older than the field lacks it
SPEC_DEFAULTS = {"channels": [], "hidden": 0, "point_count": 256, "point_feature": 256, "truncation": 0.0}


def build_from_spec(spec: dict) -> torch.nn.Module:
    spec = {**SPEC_DEFAULTS, **spec}
    return build_hang_model(spec["kind"], spec["grid"]["half_extent"], channels=tuple(spec["channels"] or ()),
                            hidden=spec["hidden"] or None, point_feature=int(spec["point_feature"]),
                            truncation=float(spec["truncation"]))


def load_hang_model(ck: ckpt.Checkpoint, device="cpu") -> tuple[torch.nn.Module, dict]:
    """Rebuild a hang checkpoint's model in eval mode on ``device``: ``(model, spec)``."""
    spec = ck.meta.get("model_spec")
    if not isinstance(spec, dict) or spec.get("kind") not in HANG_MODEL_KINDS or not isinstance(spec.get("grid"), dict):
        raise ckpt.CheckpointError(f"{ck.path}: hang checkpoint without a usable model_spec")
    model = build_from_spec(spec)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise ckpt.CheckpointError(f"{ck.path}: weights do not fit its model_spec ({str(e).splitlines()[0]})") from None
    return model.to(device).eval(), spec


# ---------------------------------------------------------------------------- the task


class HangTask:
    """The hang job for :func:`warp_sdf.training.train.train` (see the module docstring)."""

    job = "hang"
    primary_metric = "val_roc_auc"
    primary_mode = "max"
    train_metric_names = ("accuracy",)
    val_metric_names = ("val_loss", "val_roc_auc", "val_pr_auc", "val_accuracy", "val_precision", "val_recall")

    def setup(self, config: HangTrainConfig, device, rank: int, world: int) -> None:
        if config.model not in HANG_MODEL_KINDS:
            raise UsageError(f"--model must be one of {', '.join(HANG_MODEL_KINDS)}, got {config.model!r}")
        if config.label not in LABELS:
            raise UsageError(f"--label must be one of {', '.join(LABELS)}, got {config.label!r}")
        if not 0.0 < float(config.threshold) < 1.0:
            raise UsageError(f"--threshold must be a probability in (0, 1), got {config.threshold}")
        if float(config.pos_weight) < 0:
            raise UsageError(f"--pos-weight must be >= 0 (0: negatives / positives), got {config.pos_weight}")
        if not config.truncation >= 0:
            raise UsageError(f"--truncation must be >= 0 [m] (0: off), got {config.truncation}")
        if config.truncation and config.model != "sdf":
            raise UsageError(f"--truncation applies to --model sdf only, not {config.model!r}")
        self.config, self.device, self.rank, self.world = config, torch.device(device), rank, world
        self.ds = ds = open_hang_dataset(config.data)
        for split in ("train", "test"):
            if split not in ds.splits:
                raise UsageError(f"{config.data} has no {split!r} split (it has {', '.join(ds.splits)}); the hang job "
                                 "trains on 'train' and validates on 'test'")
        self.train_hs = ds.hang_samples("train")
        val_hs = ds.hang_samples("test")
        if config.label == "by_handle" and not self.train_hs.has_by_handle:
            raise UsageError(f"--label by_handle: {config.data} does not store the by_handle label (a dataset "
                             "written before it was added); train with --label success or regenerate the data")
        self.grid_meta = grid_meta_of(ds)
        y = ds.array(f"scene.{config.label}", "train").reshape(-1).astype(bool)
        self.mined_files = []
        if config.mined:
            if config.mined_repeat < 1:
                raise UsageError(f"--mined-repeat must be >= 1, got {config.mined_repeat}")
            mined = read_mined([p for p in str(config.mined).split(",") if p], ds)
            self.train_hs = MixedHangSamples(self.train_hs, mined, config.mined_repeat)
            y = np.concatenate([y, self.train_hs.labels(config.label)])
            self.mined_files = mined["files"]
        self.init_meta = self._init_meta() if config.init else None
        if len(y) != len(self.train_hs):
            raise UsageError(f"{config.data}: {len(y)} labels for {len(self.train_hs)} training samples")
        self.train_positives = int(y.sum())
        if self.train_positives == 0 or self.train_positives == len(y):
            raise UsageError(f"{config.data}: the training labels ({config.label}) are all "
                             f"{'negative' if self.train_positives == 0 else 'positive'}; nothing to learn")
        self.pos_weight = (float(len(y) - self.train_positives) / self.train_positives if config.pos_weight == 0
                           else float(config.pos_weight))
        if config.flip_y:
            lo, hi = ds.array("scene.grid_lo", "train"), ds.array("scene.grid_hi", "train")
            if not np.allclose(lo[:, 1], -hi[:, 1], atol=1e-6):
                raise UsageError(f"--flip-y: the scene grids of {config.data} are not symmetric about y = 0; "
                                 "pass --flip-y false")
        rng = np.random.default_rng(np.random.SeedSequence([config.split_seed, 0x7A1]))
        val_all = np.arange(len(val_hs))
        if len(val_all) > config.val_max_samples:
            val_all = np.sort(rng.choice(val_all, config.val_max_samples, replace=False))
        self.val_idx = val_all
        self.val_hs = val_hs.subset(val_all)
        self.val_labels = ds.array(f"scene.{config.label}", "test").reshape(-1).astype(bool)[val_all]
        self.reps = (HANG_REPRESENTATION[config.model],)
        self.points = None
        if config.model == "pointcloud":
            self.points = ScenePoints(ds, ("train", "test"), max(4 * int(config.point_count), 256))
        self._lock = threading.Lock()  # the dataset's cache is shared by the prefetch thread and validation
        self._orders: dict[int, np.ndarray] = {}
        self.manifest_sha = manifest_sha256(ds)
        self._logit_t = math.log(config.threshold / (1 - config.threshold))

    def train_size(self) -> int:
        return len(self.train_hs)

    def build_model(self) -> torch.nn.Module:
        model = build_from_spec(model_spec(self.config, self.grid_meta))
        if self.config.init:
            model.load_state_dict(self._init_ck["model"])
        return model

    _SPEC_KEYS = ("kind", "channels", "hidden", "point_count", "point_feature", "truncation", "grid")

    def _init_meta(self) -> dict:
        """Load ``--init``, refuse a checkpoint of another model spec; its provenance for the meta."""
        # a checkpoint older than a spec field was built with that field's default (build_from_spec)
        self._init_ck, meta = ckpt.load_init(self.config.init, "hang", model_spec(self.config, self.grid_meta),
                                             self._SPEC_KEYS, "--model / --channels / --hidden / --truncation",
                                             defaults=SPEC_DEFAULTS)
        return meta

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            if len(self._orders) >= 2:
                self._orders.pop(min(self._orders))
            self._orders[epoch] = epoch_order(self.train_hs, epoch, self.config.seed)
        return self._orders[epoch]

    def _read(self, hs, idx) -> dict:
        with self._lock:
            raw = hs.read(idx)
        if self.points is not None:
            raw.update(self.points.batch(raw["scene"]))
        return raw

    def read(self, positions):
        idx = np.concatenate([self._order(e)[p] for e, p in positions])
        return self._read(self.train_hs, idx)

    def prepare(self, raw, generator):
        B = len(raw["scene"])
        flip = (torch.rand(B, generator=generator) < 0.5) if self.config.flip_y else None
        inputs = render_hang_batch(raw, self.device, self.reps, self.config.point_count, generator, flip)
        label = torch.as_tensor(raw[self.config.label]).to(self.device, torch.float32)
        return inputs, label

    def loss(self, model, batch):
        inputs, label = batch
        logit = model(inputs)
        loss = F.binary_cross_entropy_with_logits(logit, label, pos_weight=torch.tensor(self.pos_weight, device=logit.device))
        acc = ((logit.detach() >= self._logit_t) == label.bool()).float().mean()
        return loss, {"accuracy": acc}

    def validate(self, model) -> dict[str, float]:
        n = len(self.val_hs)
        if n == 0:
            return {}
        logits = torch.zeros(n, dtype=torch.float64, device=self.device)
        mine = np.array_split(np.arange(n), self.world)[self.rank]
        bs = max(1, self.config.batch_size)
        for i in range(0, len(mine), bs):
            part = mine[i:i + bs]
            raw = self._read(self.val_hs, part)
            inputs = render_hang_batch(raw, self.device, self.reps, self.config.point_count)
            logits[torch.as_tensor(part, device=self.device)] = model(inputs).double()
        s = all_reduce_sum(logits).cpu().numpy()
        y = self.val_labels
        st = torch.from_numpy(s)
        w = torch.where(torch.from_numpy(y), self.pos_weight, 1.0).double()
        bce = float((F.binary_cross_entropy_with_logits(st, torch.from_numpy(y).double(), reduction="none") * w).mean())
        t = threshold_metrics(s, y, self.config.threshold)
        return {"val_loss": bce, "val_roc_auc": roc_auc(s, y), "val_pr_auc": average_precision(s, y),
                "val_accuracy": t["accuracy"], "val_precision": t["precision"], "val_recall": t["recall"]}

    def meta(self) -> dict:
        ds = self.ds
        from warp_sdf.training.models import parameter_count

        return {
            "model_spec": dict(model_spec(self.config, self.grid_meta, self.pos_weight),
                               parameters=parameter_count(self.build_model())),
            "dataset": {"id": ds.manifest["id"], "root": str(Path(ds.root).resolve()), "kind": ds.kind, "seed": ds.seed,
                        "manifest_sha256": self.manifest_sha, "config_name": ds.config.get("name"),
                        "grid": dict(self.grid_meta), "scenes": len(ds), "splits": list(ds.splits),
                        "has_by_handle": bool(self.train_hs.has_by_handle), "source": ds.manifest.get("source")},
            "split": {"train": "train", "validation": "test", "train_samples": len(self.train_hs),
                      "train_positives": self.train_positives, "val_samples_used": len(self.val_hs),
                      "val_positives": int(self.val_labels.sum()), "val_subset_seed": self.config.split_seed},
            "imbalance": {"method": "BCE pos_weight (uniform batches)", "pos_weight": self.pos_weight,
                          "train_positive_rate": self.train_positives / len(self.train_hs)},
            **({"mined": {"files": self.mined_files, "repeat": int(self.config.mined_repeat),
                          "poses": int(self.train_hs.n_mined)}} if self.mined_files else {}),
            **({"init": self.init_meta} if self.init_meta else {}),
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"split.val_samples": torch.from_numpy(np.asarray(self.val_idx, np.int64))}

    def check_resume(self, meta: dict, tensors: dict) -> None:
        d = meta.get("dataset", {})
        if d.get("id") != self.ds.manifest["id"] or d.get("manifest_sha256") != self.manifest_sha:
            raise UsageError(f"--resume: the run was trained on dataset {d.get('id')} (manifest sha256 "
                             f"{str(d.get('manifest_sha256'))[:12]}...), but {self.config.data} is "
                             f"{self.ds.manifest['id']} ({self.manifest_sha[:12]}...)")
        if not torch.equal(tensors["split.val_samples"], torch.from_numpy(np.asarray(self.val_idx, np.int64))):
            raise UsageError("--resume: the validation samples differ from the checkpoint's")


# ---------------------------------------------------------------------------- CLI


_HELP = {
    "model": "model kind",
    "data": "hang dataset directory (warp-sdf datagen hang; splits train and test)",
    "seed": "seed of the initialisation, sample order and augmentation",
    "max_steps": "optimiser steps (the schedule spans them)",
    "batch_size": "samples per step over all processes",
    "lr": "peak learning rate (AdamW)",
    "weight_decay": "AdamW weight decay",
    "warmup_steps": "linear warm-up steps",
    "min_lr_ratio": "final learning rate / peak (cosine)",
    "grad_clip": "gradient norm clip (0: off)",
    "val_every": "validate every N steps",
    "val_max_samples": "validation samples of the test split at most (a seeded subset)",
    "checkpoint_every": "write RUN/last.pt every N steps",
    "log_every": "CSV / rerun row every N steps",
    "label": "training label",
    "channels": "CNN widths per level, comma-separated (empty: 16,32,64,64)",
    "hidden": "head width (0: default)",
    "point_count": "points per object (pointcloud)",
    "point_feature": "PointNet feature width",
    "truncation": "sdf model input tanh(sdf / this) [m] (0: plain SDF / 0.05 m)",
    "pos_weight": "BCE weight of the positives (0: negatives/positives of the training labels)",
    "threshold": "predict success where p >= this (validation, eval, the planner's -log threshold)",
    "flip_y": "mirror training samples in y with probability 1/2 (true/false)",
    "mined": "eval hang-plan --check-restarts row files (comma-separated) on this dataset's train split: their "
             "drop-tested poses join the training set",
    "mined_repeat": "each mined pose appears this many times per epoch",
    "init": "start from this hang checkpoint's weights (same model spec; fine-tuning)",
}


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """The config flags of ``warp-sdf train hang``."""
    add_config_arguments(parser, HangTrainConfig, _HELP, choices={"model": HANG_MODEL_KINDS, "label": LABELS},
                         skip=("job", "val_fraction", "split_seed"))


def config_from_args(args, resume_from: Path | None = None) -> HangTrainConfig:
    """Resolve the config: defaults, the checkpoint's (on ``--resume``), the flags given."""
    return job_config(HangTrainConfig, args, resume_from, "hang", "a hang dataset from warp-sdf datagen hang")


#: the job's config class (the job-module protocol of warp_sdf.training.train.JOBS)
TRAIN_CONFIG = HangTrainConfig


def make_task() -> HangTask:
    """The task object for :func:`warp_sdf.training.train.train`."""
    return HangTask()


def summary(result: dict, config: HangTrainConfig) -> str:
    """One line of the final validation numbers."""
    v = result.get("val") or {}
    parts = [f"{k[4:]} {v[k]:.3f}" for k in ("val_roc_auc", "val_pr_auc", "val_precision", "val_recall", "val_loss")
             if v.get(k) is not None]
    return "validation (test split) " + (", ".join(parts) if parts else "not run")
