"""The dynamics job: F_flow / F and the baselines on push datasets, plugged into the training loop.

``warp-sdf train dynamics --data DIR --out RUN [--model flow|direct|occupancy|pointcloud|rigid]``.
Loss: eq. (5) on X_h as the mean squared SDF error over the grid nodes, in mm^2
(:func:`warp_sdf.training.functionals.dynamics_loss`). Validation: RMSE [mm] on the
held-out scenes, pooled over nodes and samples (``sqrt(mean_samples mean_x err^2)``),
for all samples, contact steps and no-contact steps, with the identity model's
numbers on the same samples beside it.

``--boundary-weight W`` (default 0: eq. (5) as the paper writes it) weights each node's
squared error by ``1 + W exp(-|phi1_t| / boundary_width)``: near the object's surface,
where a rotation changes the SDF, rather than in the far field, where the SDF is nearly
radial and only the translation shows (``eval dynamics`` reports the rotation gain
this is for). ``--init CKPT`` starts from a dynamics checkpoint's weights (same model
spec), to fine-tune.

``--pose-weight W`` (rigid only; default 0) adds W times the squared error of F_rigid's
predicted step against Newton's (the data's poses at t-1 and t, in the model's own
parametrisation: the centroid's translation and the rotation about it), in mm^2 with the
rotation as the arc at ``--pose-radius`` (default 50 mm, about an object's half size):
the rigid step is what a planner executes 30 times open loop, and the SDF loss sees a
rotation only near the surface.
"""

from __future__ import annotations

import argparse
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from warp_sdf.errors import UsageError
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.data import epoch_order, grid_of, manifest_sha256, render_push_batch, split_scenes
from warp_sdf.training.functionals import dynamics_loss
from warp_sdf.training.models import MODEL_KINDS, build_dynamics_model, parameter_count, rotate_2d
from warp_sdf.training.train import TrainConfig, add_config_arguments, all_reduce_sum, job_config

__all__ = [
    "DynamicsTrainConfig",
    "DynamicsTask",
    "REPRESENTATION",
    "open_push_dataset",
    "manifest_sha256",
    "load_dynamics_model",
    "add_train_arguments",
    "config_from_args",
    "TRAIN_CONFIG",
    "make_task",
    "summary",
]

#: input representation each model kind is rendered in
REPRESENTATION = {"flow": "sdf", "direct": "sdf", "occupancy": "occupancy", "pointcloud": "points", "identity": "sdf",
                  "rigid": "sdf"}


@dataclass
class DynamicsTrainConfig(TrainConfig):
    """The dynamics job's config (units m; see :class:`TrainConfig` for the shared fields).

    Attributes:
        history: l, past object observations the model sees (paper: 1).
        point_count: points per object and time for the point-cloud model.
        channels: U-Net widths per level (flow, direct, occupancy; rigid: its encoder) or decoder widths
            (pointcloud); empty for the model's default.
        point_feature: PointNet global feature width.
        grid_shape: nodes per axis of the grid the model reads and writes, over the dataset's
            X_h; empty: the dataset's grid. A coarser grid makes a cheaper planning-time model:
            the body-frame SDFs are resampled to it (:func:`warp_sdf.resample`) and posed there,
            as the planner does.
        boundary_weight, boundary_width: the loss's weight near the surface (module docstring);
            0: eq. (5) unweighted.
        init: a dynamics checkpoint whose weights start the run (its model spec must match).
        pose_weight, pose_radius: the rigid step's supervised loss (module docstring); 0: off.
    """

    job: str = "dynamics"
    model: str = "flow"
    history: int = 1
    point_count: int = 128
    channels: tuple = ()
    point_feature: int = 256
    grid_shape: tuple = ()
    boundary_weight: float = 0.0
    boundary_width: float = 0.01
    init: str = ""
    pose_weight: float = 0.0
    pose_radius: float = 0.05


def true_rigid_step(poses: torch.Tensor, center: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton's step from t-1 to t in F_rigid's parametrisation.

    Args:
        poses: ``(B, 2, 3)`` object poses (x, y, theta) at t-1 and t [m, rad].
        center: ``(B, 2)`` the point the rotation is about (the model's centroid at t-1) [m].
    Returns:
        ``(u (B, 2) [m], delta (B,) [rad])``: the displacement of ``center`` under the step
        ``q_t q_{t-1}^-1`` and its rotation, wrapped to (-pi, pi].
    """
    r0, r1 = poses[:, 0, :2], poses[:, 1, :2]
    delta = torch.remainder(poses[:, 1, 2] - poses[:, 0, 2] + math.pi, 2 * math.pi) - math.pi
    return rotate_2d(center - r0, delta) + r1 - center, delta


def model_grid(config: DynamicsTrainConfig, data_grid):
    """The grid the model works on: ``config.grid_shape`` nodes over the dataset's X_h."""
    import warp_sdf as ws

    if not config.grid_shape:
        return data_grid
    shape = tuple(int(v) for v in config.grid_shape)
    if len(shape) != len(data_grid.shape) or min(shape) < 8:
        raise UsageError(f"--grid-shape must give {len(data_grid.shape)} node counts of at least 8, got "
                         f"{','.join(map(str, shape))}")
    return ws.Grid(data_grid.lo, data_grid.hi, shape)


def open_push_dataset(root):
    """Open a push dataset, with one-line errors naming the directory."""
    from warp_sdf.sim.storage import DatasetError, open_dataset

    try:
        ds = open_dataset(root)
    except DatasetError as e:
        raise UsageError(str(e)) from None
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"{root}: not a readable warp-sdf dataset ({e})") from None
    if ds.kind != "push":
        raise UsageError(f"{root} is a {ds.kind!r} dataset; the dynamics job needs a push dataset "
                         "(warp-sdf datagen push)")
    return ds


def _grid_meta(grid) -> dict:
    return {"lo": list(grid.lo), "hi": list(grid.hi), "shape": list(grid.shape)}


def grid_from_meta(meta: dict):
    """The :class:`warp_sdf.Grid` of a checkpoint's grid entry (the inverse of ``_grid_meta``)."""
    import warp_sdf as ws

    return ws.Grid(tuple(meta["lo"]), tuple(meta["hi"]), tuple(meta["shape"]))


def model_spec(config: DynamicsTrainConfig, grid) -> dict:
    """What :func:`load_dynamics_model` needs to rebuild the model."""
    return {"kind": config.model, "history": config.history, "channels": list(config.channels),
            "point_count": config.point_count, "point_feature": config.point_feature,
            "representation": REPRESENTATION[config.model], "grid": _grid_meta(grid)}


def build_from_spec(spec: dict) -> torch.nn.Module:
    g = spec["grid"]
    return build_dynamics_model(spec["kind"], g["lo"], g["hi"], g["shape"], history=spec["history"],
                                channels=tuple(spec["channels"]) or None, point_feature=spec.get("point_feature", 256))


def load_dynamics_model(ck: ckpt.Checkpoint, device="cpu") -> tuple[torch.nn.Module, dict]:
    """Rebuild a checkpoint's model in eval mode on ``device``: ``(model, spec)``."""
    spec = ck.meta.get("model_spec")
    if not isinstance(spec, dict) or spec.get("kind") not in MODEL_KINDS:
        raise ckpt.CheckpointError(f"{ck.path}: dynamics checkpoint without a usable model_spec")
    model = build_from_spec(spec)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise ckpt.CheckpointError(f"{ck.path}: weights do not fit its model_spec ({str(e).splitlines()[0]})") from None
    return model.to(device).eval(), spec


class DynamicsTask:
    """The dynamics job for :func:`warp_sdf.training.train.train` (see the module docstring)."""

    job = "dynamics"
    primary_metric = "val_rmse_mm"
    primary_mode = "min"
    train_metric_names = ("rmse_mm",)
    val_metric_names = ("val_rmse_mm", "val_rmse_contact_mm", "val_rmse_free_mm", "val_identity_rmse_contact_mm",
                        "val_identity_rmse_free_mm", "val_ratio_contact")

    def setup(self, config: DynamicsTrainConfig, device, rank: int, world: int) -> None:
        if config.model not in MODEL_KINDS:
            raise UsageError(f"--model must be one of {', '.join(MODEL_KINDS)}, got {config.model!r}")
        self.config, self.device, self.rank, self.world = config, torch.device(device), rank, world
        self.ds = open_push_dataset(config.data)
        self.data_grid = grid_of(self.ds.config)
        self.grid = model_grid(config, self.data_grid)
        pairs = self.ds.push_pairs(history=config.history)
        if len(pairs) == 0:
            raise UsageError(f"{config.data}: no training pairs (all {pairs.candidates} candidates skipped: {pairs.skipped})")
        self.pairs = pairs
        self.train_scenes, self.val_scenes = split_scenes(pairs.scene_of, config.val_fraction, config.split_seed)
        self.train_pairs = pairs.subset(np.isin(pairs.scene_of, self.train_scenes))
        val_all = np.flatnonzero(np.isin(pairs.scene_of, self.val_scenes))
        rng = np.random.default_rng(np.random.SeedSequence([config.split_seed, 0x7A1]))
        if len(val_all) > config.val_max_samples:
            val_all = np.sort(rng.choice(val_all, config.val_max_samples, replace=False))
        self.val_pairs = pairs.subset(val_all)
        if len(self.train_pairs) == 0:
            raise UsageError(f"{config.data}: no training pairs left after holding out {len(self.val_scenes)} scenes")
        self.reps = (REPRESENTATION[config.model],)
        self._lock = threading.Lock()  # the dataset's cache is shared by the prefetch thread and validation
        self._order = _EpochOrders(self.train_pairs, config.seed)
        self._identity = None
        self.manifest_sha = manifest_sha256(self.ds)
        if config.pose_weight < 0 or not config.pose_radius > 0:
            raise UsageError(f"--pose-weight must be >= 0 and --pose-radius > 0, got {config.pose_weight} and "
                             f"{config.pose_radius}")
        if config.pose_weight > 0 and config.model != "rigid":
            raise UsageError(f"--pose-weight supervises F_rigid's step; --model {config.model} predicts no step "
                             "(use --model rigid)")
        if config.boundary_weight < 0 or not config.boundary_width > 0:
            raise UsageError(f"--boundary-weight must be >= 0 and --boundary-width > 0, got {config.boundary_weight} "
                             f"and {config.boundary_width}")
        self.init_meta = self._init_meta() if config.init else None
        if config.pose_weight > 0:
            self.train_metric_names = ("rmse_mm", "step_translation_mm", "step_rotation_mrad")

    _SPEC_KEYS = ("kind", "history", "channels", "point_count", "point_feature", "grid")

    def _init_meta(self) -> dict:
        """Load ``--init``, refuse a checkpoint of another model spec; its provenance for the meta."""
        self._init_ck, meta = ckpt.load_init(self.config.init, "dynamics", model_spec(self.config, self.grid),
                                             self._SPEC_KEYS, "--model / --channels / --grid-shape / --history")
        return meta

    def train_size(self) -> int:
        return len(self.train_pairs)

    def build_model(self) -> torch.nn.Module:
        model = build_from_spec(model_spec(self.config, self.grid))
        if self.config.init:
            model.load_state_dict(self._init_ck["model"])
        return model

    def read(self, positions):
        idx = np.concatenate([self._order(e)[p] for e, p in positions])
        with self._lock:
            return self.train_pairs.read(idx)

    def prepare(self, raw, generator):
        inputs, target, contact = render_push_batch(raw, self.data_grid, self.device, self.reps,
                                                    self.config.point_count, generator, model_grid=self.grid)
        poses = torch.as_tensor(raw["object_pose"][:, -2:]).to(self.device, torch.float32)
        return inputs, target, contact, poses

    def loss(self, model, batch):
        inputs, target, _, poses = batch
        cfg = self.config
        if cfg.pose_weight > 0:
            # the rigid model's forward, with its step kept for the supervised term
            pred, u, delta, center = model(inputs, with_step=True)
        else:
            pred = model(inputs)
        if cfg.boundary_weight > 0:
            w = 1.0 + cfg.boundary_weight * torch.exp(-target.abs() / cfg.boundary_width)
            e2 = (pred - target).square() * 1e6
            loss = (w * e2).mean() / w.mean()
            metrics = {"rmse_mm": e2.detach().mean().sqrt()}
        else:
            loss = dynamics_loss(pred, target)
            metrics = {"rmse_mm": loss.detach().sqrt()}
        if cfg.pose_weight > 0:
            u_true, delta_true = true_rigid_step(poses, center.detach())
            et = (u - u_true).square().sum(1) * 1e6
            er = ((delta - delta_true) * cfg.pose_radius).square() * 1e6
            loss = loss + cfg.pose_weight * (et + er).mean()
            metrics.update(step_translation_mm=et.detach().mean().sqrt(), step_rotation_mrad=(
                (delta - delta_true).detach().square().mean().sqrt() * 1e3))
        return loss, metrics

    #: validation batches are kept in memory up to this many bytes (the held-out pairs are fixed)
    VAL_CACHE_BYTES = 1 << 29

    def _val_batches(self):
        """This rank's validation pairs as raw batches. The first validation reads them and keeps them
        (up to :attr:`VAL_CACHE_BYTES`): they come from scenes spread over every shard, so reading them
        again would decode every shard of the dataset at each validation and evict the shards the
        training order is reading (on the paper push set, 30 shards: about 10 s a validation on the H100)."""
        if getattr(self, "_val_cache", None) is not None:
            yield from self._val_cache
            return
        bs = max(1, self.config.batch_size)
        mine = np.array_split(np.arange(len(self.val_pairs)), self.world)[self.rank]
        kept, size = [], 0
        for i in range(0, len(mine), bs):
            with self._lock:
                raw = self.val_pairs.read(mine[i:i + bs])
            size += sum(v.nbytes for v in raw.values())
            if kept is not None and size <= self.VAL_CACHE_BYTES:
                kept.append(raw)
            else:
                kept = None  # too large to keep: read again next time
            yield raw
        self._val_cache = kept

    def validate(self, model) -> dict[str, float]:
        n = len(self.val_pairs)
        if n == 0:
            return {}
        sums = torch.zeros(6, dtype=torch.float64, device=self.device)  # model c/f, identity c/f, count c/f
        for raw in self._val_batches():
            inputs, target, contact = render_push_batch(raw, self.data_grid, self.device, self.reps,
                                                        self.config.point_count, model_grid=self.grid)
            mse = (model(inputs) - target).square().flatten(1).mean(1).double()
            mse_id = (inputs["object_sdf"][:, -1] - target).square().flatten(1).mean(1).double()
            c = contact.bool()
            sums += torch.stack([mse[c].sum(), mse[~c].sum(), mse_id[c].sum(), mse_id[~c].sum(),
                                 c.sum().double(), (~c).sum().double()])
        s = all_reduce_sum(sums).cpu().tolist()
        mm = lambda total, count: math.sqrt(total / count) * 1e3 if count else None  # noqa: E731
        out = {"val_rmse_mm": mm(s[0] + s[1], s[4] + s[5]), "val_rmse_contact_mm": mm(s[0], s[4]),
               "val_rmse_free_mm": mm(s[1], s[5]), "val_identity_rmse_contact_mm": mm(s[2], s[4]),
               "val_identity_rmse_free_mm": mm(s[3], s[5])}
        c, ic = out["val_rmse_contact_mm"], out["val_identity_rmse_contact_mm"]
        out["val_ratio_contact"] = c / ic if c is not None and ic else None
        return out

    def meta(self) -> dict:
        ds = self.ds
        return {
            "model_spec": dict(model_spec(self.config, self.grid), parameters=parameter_count(self.build_model())),
            "dataset": {"id": ds.manifest["id"], "root": str(Path(ds.root).resolve()), "kind": ds.kind, "seed": ds.seed,
                        "manifest_sha256": self.manifest_sha, "config_name": ds.config.get("name"),
                        "grid": _grid_meta(self.data_grid), "scenes": len(ds), "pairs": len(self.pairs),
                        "candidates": int(self.pairs.candidates), "skipped": dict(self.pairs.skipped),
                        "source": ds.manifest.get("source")},
            "split": {"seed": self.config.split_seed, "val_fraction": self.config.val_fraction,
                      "train_scenes": len(self.train_scenes), "val_scenes": len(self.val_scenes),
                      "train_pairs": len(self.train_pairs), "val_pairs_used": len(self.val_pairs)},
            **({"init": self.init_meta} if self.init_meta else {}),
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"split.train_scenes": torch.from_numpy(self.train_scenes),
                "split.val_scenes": torch.from_numpy(self.val_scenes)}

    def check_resume(self, meta: dict, tensors: dict) -> None:
        d = meta.get("dataset", {})
        if d.get("id") != self.ds.manifest["id"] or d.get("manifest_sha256") != self.manifest_sha:
            raise UsageError(f"--resume: the run was trained on dataset {d.get('id')} (manifest sha256 "
                             f"{str(d.get('manifest_sha256'))[:12]}...), but {self.config.data} is "
                             f"{self.ds.manifest['id']} ({self.manifest_sha[:12]}...)")
        if not torch.equal(tensors["split.val_scenes"], torch.from_numpy(self.val_scenes)):
            raise UsageError("--resume: the scene split differs from the checkpoint's")


class _EpochOrders:
    def __init__(self, pairs, seed):
        self.pairs, self.seed, self.cache = pairs, seed, {}

    def __call__(self, epoch: int) -> np.ndarray:
        if epoch not in self.cache:
            if len(self.cache) >= 2:
                self.cache.pop(min(self.cache))
            self.cache[epoch] = epoch_order(self.pairs, epoch, self.seed)
        return self.cache[epoch]


_HELP = {
    "model": "model kind",
    "data": "push dataset directory (warp-sdf datagen push)",
    "seed": "seed of the initialisation and sample order",
    "max_steps": "optimiser steps (the schedule spans them)",
    "batch_size": "samples per step over all processes",
    "lr": "peak learning rate (AdamW)",
    "weight_decay": "AdamW weight decay",
    "warmup_steps": "linear warm-up steps",
    "min_lr_ratio": "final learning rate / peak (cosine)",
    "grad_clip": "gradient norm clip (0: off)",
    "val_fraction": "share of scenes held out for validation",
    "split_seed": "seed of the scene split",
    "val_every": "validate every N steps",
    "val_max_samples": "validation samples at most",
    "checkpoint_every": "write RUN/last.pt every N steps",
    "log_every": "CSV / rerun row every N steps",
    "history": "past object observations l",
    "point_count": "points per object and time (pointcloud)",
    "channels": "network widths, comma-separated (empty: default)",
    "grid_shape": "model grid nodes per axis over X_h, comma-separated (empty: the dataset's; e.g. 70,70 for a "
                  "cheaper planning-time model)",
    "point_feature": "PointNet feature width",
    "boundary_weight": "extra loss weight near the object's surface, 1 + W exp(-|phi_t| / width) (0: eq. 5 as in "
                       "the paper)",
    "boundary_width": "that weight's decay length [m]",
    "init": "start from this dynamics checkpoint's weights (same model spec; fine-tuning)",
    "pose_weight": "rigid only: weight of the squared error of the predicted step against the data's (mm^2; 0: "
                   "off)",
    "pose_radius": "the arc radius that turns the step's rotation error into mm [m]",
}


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """The config flags of ``warp-sdf train dynamics``."""
    add_config_arguments(parser, DynamicsTrainConfig, _HELP, choices={"model": MODEL_KINDS})


def config_from_args(args, resume_from: Path | None = None) -> DynamicsTrainConfig:
    """Resolve the config: defaults, the checkpoint's (on ``--resume``), the flags given."""
    return job_config(DynamicsTrainConfig, args, resume_from, "dynamics", "a push dataset from warp-sdf datagen push")


#: the job's config class (the job-module protocol of warp_sdf.training.train.JOBS)
TRAIN_CONFIG = DynamicsTrainConfig


def make_task() -> DynamicsTask:
    """The task object for :func:`warp_sdf.training.train.train`."""
    return DynamicsTask()


def summary(result: dict, config: DynamicsTrainConfig) -> str:
    """One line of the final validation numbers."""
    v = result.get("val") or {}
    parts = [f"{k[4:]} {v[k]:.3f}" for k in ("val_rmse_mm", "val_rmse_contact_mm", "val_rmse_free_mm",
                                              "val_identity_rmse_contact_mm") if v.get(k) is not None]
    return "validation " + (", ".join(parts) if parts else "not run")
