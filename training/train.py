"""One training loop for the learned models (``warp-sdf train dynamics|hang``).

The loop knows nothing about pushing or hanging: a *task* supplies the data, the
model, the loss and the validation (:class:`Task`; the dynamics job's is
:class:`warp_sdf.training.dynamics.DynamicsTask`). The loop does the rest, the
same way for every job:

* a resolved config (:class:`TrainConfig`, or a job's subclass) stored in every
  checkpoint and in ``RUN/config.json``;
* AdamW with linear warm-up and cosine decay to ``min_lr_ratio * lr``, gradient clipping;
* the sample order is a function of (seed, step): batch ``k`` holds items
  ``[k B, (k+1) B)`` of the stream of seeded epoch permutations, so a resumed run
  reads the same batches; randomness inside a step (augmentation) comes from a
  generator seeded by (seed, step);
* reading runs one batch ahead in a thread (:class:`~warp_sdf.training.data.Prefetcher`),
  rendering and the step run on the device;
* periodic validation; ``RUN/curves.csv`` (one row per ``log_every`` steps, full
  float precision) and the same scalars in ``RUN/train.rrd`` (rerun, rebuilt from the
  CSV on resume);
* ``RUN/last.pt``: weights, optimiser, RNG state, step, the open logging window,
  config, dataset id and manifest sha256, split, git commit, command line, written
  atomically every ``checkpoint_every`` steps, at the end, on SIGTERM, at
  ``--halt-at-step`` and at ``--time-limit``; ``RUN/best.pt`` (weights only) at the
  best validation; ``RUN/model.pt`` (weights only) when ``max_steps`` is reached.
  ``--resume`` continues from ``last.pt`` exactly: on one device, the losses of a
  killed and resumed run equal those of an uninterrupted one bit for bit;
* DistributedDataParallel when launched by ``torchrun`` (``WORLD_SIZE > 1``): each
  rank takes its slice of every global batch, gradients are averaged, rank 0 writes.
  One process by default.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch

from warp_sdf.errors import UsageError
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.data import Prefetcher, batch_positions

__all__ = [
    "TrainConfig",
    "Task",
    "RunOptions",
    "train",
    "resolve_device",
    "distributed_env",
    "all_reduce_sum",
    "run_provenance",
    "options_from_args",
    "add_config_arguments",
    "resolve_config",
    "JOBS",
    "add_arguments",
    "run",
]

LAST, BEST, FINAL, CURVES, RECORDING, CONFIG_JSON = "last.pt", "best.pt", "model.pt", "curves.csv", "train.rrd", "config.json"


@dataclass
class TrainConfig:
    """What a training run *is* (stored in every checkpoint). Jobs subclass it for their own fields.

    Attributes:
        job: ``"dynamics"`` or ``"hang"``.
        model: the job's model kind (dynamics: flow, direct, occupancy, pointcloud, rigid).
        data: dataset directory.
        seed: seeds the model's initialisation and the sample order.
        max_steps: optimiser steps; the learning-rate schedule spans them.
        batch_size: samples per step over all processes (divisible by the world size).
        lr: peak learning rate (AdamW).
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up from 0 to ``lr``.
        min_lr_ratio: the cosine decay ends at ``min_lr_ratio * lr``.
        grad_clip: clip the global gradient norm to this (0: off).
        val_fraction: share of scenes held out for validation.
        split_seed: seeds the scene split (recorded; keep it fixed across models so
            they share the split).
        val_every: validate every this many steps (and at the end).
        val_max_samples: validation samples at most (a seeded subset of the held-out scenes).
        checkpoint_every: write ``last.pt`` every this many steps.
        log_every: one CSV row (and rerun scalars) every this many steps.
    """

    job: str = ""
    model: str = ""
    data: str = ""
    seed: int = 0
    max_steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    val_fraction: float = 0.1
    split_seed: int = 0
    val_every: int = 250
    val_max_samples: int = 2048
    checkpoint_every: int = 250
    log_every: int = 10


@dataclass
class RunOptions:
    """How a run is executed (not part of what it is; may change on ``--resume``).

    Attributes:
        out: run directory.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
        resume: continue from ``out/last.pt``.
        halt_at_step: stop (checkpointed, as if killed) once this step is done.
        time_limit: stop (checkpointed) after this many seconds [s].
        progress: show a progress bar.
        rerun: write ``out/train.rrd``.
        threads: torch CPU threads (None: torch's default).
    """

    out: str = ""
    device: str = "auto"
    resume: bool = False
    halt_at_step: int | None = None
    time_limit: float | None = None
    progress: bool = True
    rerun: bool = True
    threads: int | None = None


class Task(Protocol):
    """What a job plugs into :func:`train`.

    ``setup`` opens the data (and splits it) and is called once per process before
    anything else; ``read`` runs in the prefetch thread (CPU, numpy); ``prepare``,
    ``loss`` and ``validate`` run in the main thread on ``device``.
    """

    job: str
    primary_metric: str  # a key of validate()'s result, e.g. "val_rmse_mm"
    primary_mode: str  # "min" or "max"
    train_metric_names: tuple[str, ...]  # keys of loss()'s metrics (besides "loss")
    val_metric_names: tuple[str, ...]

    def setup(self, config: TrainConfig, device: torch.device, rank: int, world: int) -> None: ...
    def train_size(self) -> int: ...
    def build_model(self) -> torch.nn.Module: ...
    def read(self, positions: list[tuple[int, np.ndarray]]) -> Any: ...
    def prepare(self, raw: Any, generator: torch.Generator) -> Any: ...
    def loss(self, model: torch.nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...
    def validate(self, model: torch.nn.Module) -> dict[str, float]: ...
    def meta(self) -> dict: ...
    def tensors(self) -> dict[str, torch.Tensor]: ...
    def check_resume(self, meta: dict, tensors: dict) -> None: ...


# ---------------------------------------------------------------------------- helpers


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` -> CUDA when present else CPU; ``"cuda"`` -> this process's GPU; refuses CUDA without one."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name}: no CUDA device is available (torch {torch.__version__}, "
                             f"cuda build {torch.version.cuda}); use --device cpu")
        if name == "cuda":
            name = f"cuda:{local_rank}"
        dev = torch.device(name)
        torch.cuda.set_device(dev)
        return dev
    if name != "cpu":
        raise UsageError(f"--device must be auto, cpu, cuda or cuda:N, got {name!r}")
    return torch.device("cpu")


# True once train() has started a torch.distributed process group in this process. torch
# keeps the backend's worker threads until the process exits (destroy_process_group does not
# join them), and a gloo worker may still be releasing the last collective's tensors, which
# takes the GIL, when the interpreter shuts down: the process then aborts ("terminate called
# without an active exception", SIGABRT) after a run that finished (seen here in 2 of ~80
# two-process runs; pytorch/pytorch#179291 describes it). warp_sdf.cli.entry therefore ends
# such a process with os._exit after flushing its streams, skipping interpreter shutdown.
started_process_group = False


def distributed_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's environment ((0, 1, 0) without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """Sum a tensor over all processes (identity in a one-process run)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        values = values.clone()
        torch.distributed.all_reduce(values)
    return values


def run_provenance() -> dict:
    """Git commit, command line, versions, machine and time, for checkpoints and results."""
    from warp_sdf.sim.storage import package_versions, source_revision

    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpu_count": os.cpu_count(), "python": platform.python_version()}
    if torch.cuda.is_available():
        machine["cuda_device"] = torch.cuda.get_device_name()
    return {"source": source_revision(), "command": list(sys.argv), "versions": package_versions(),
            "machine": machine, "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def _lr_at(step: int, c: TrainConfig) -> float:
    if c.warmup_steps > 0 and step < c.warmup_steps:
        return c.lr * (step + 1) / c.warmup_steps
    span = max(1, c.max_steps - c.warmup_steps)
    t = min(1.0, (step - c.warmup_steps) / span)
    return c.lr * (c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def _step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step)) % (2**63))


class _Curves:
    """``curves.csv`` (rank 0) and the rerun recording's scalars."""

    def __init__(self, out: Path, columns: list[str], start_step: int, rerun: bool, config, resume: bool):
        self.path = out / CURVES
        self.columns = columns
        kept: list[dict] = []
        if resume and self.path.exists():
            with open(self.path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns)
            w.writeheader()
            for r in kept:
                w.writerow({k: r.get(k, "") for k in columns})
        self.rec = None
        if rerun:
            from warp_sdf import viz

            self.rec = viz.new_recording(out / RECORDING, application_id="warp_sdf_train", config=config)
            for r in kept:  # a resumed recording starts with the history it continues
                self._log(r)

    def _log(self, row: dict) -> None:
        from warp_sdf import viz

        step = int(row["step"])
        for k in self.columns:
            if k in ("step", "epoch") or row.get(k) in (None, ""):
                continue
            name = k.replace("train_", "train/", 1) if k.startswith("train_") else k.replace("val_", "val/", 1)
            viz.log_scalar(self.rec, name, float(row[k]), step)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow({k: _fmt(row.get(k)) for k in self.columns})
        if self.rec is not None:
            self._log({k: _fmt(v) for k, v in row.items()})

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


# ---------------------------------------------------------------------------- the loop


def train(task: Task, config: TrainConfig, options: RunOptions, on_step: Callable[[int, float], None] | None = None) -> dict:
    """Train ``task``'s model under ``config``; see the module docstring.

    Args:
        task: the job (data, model, loss, validation).
        config: resolved config (with ``--resume`` it must equal the checkpoint's,
            apart from ``max_steps``).
        options: run control.
        on_step: called as ``on_step(step, loss)`` after every optimiser step (rank 0).
    Returns:
        ``{"step", "stopped" (None | "halt" | "time" | "signal"), "best", "val", "out"}``.
    """
    rank, world, local_rank = distributed_env()
    device = resolve_device(options.device, local_rank)
    threads_before = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(int(options.threads))
    out = Path(options.out)
    if config.batch_size % world:
        raise UsageError(f"--batch-size {config.batch_size} is not divisible by the {world} processes")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        global started_process_group
        started_process_group = True
    last = out / LAST
    if rank == 0:
        if last.exists() and not options.resume:
            raise UsageError(f"{last} exists: pass --resume to continue that run, or choose another --out")
        if options.resume and not last.exists():
            raise UsageError(f"--resume: {last} not found (nothing to resume; drop --resume to start)")
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(config.seed)
    np.random.seed(config.seed % 2**32)
    task.setup(config, device, rank, world)
    model = task.build_model().to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    step, best, window = 0, None, {"loss": 0.0, "count": 0, "metrics": {}}
    if options.resume:
        ck = ckpt.load_checkpoint(last, job=task.job)
        _check_same_config(last, ck.meta["config"], config)
        task.check_resume(ck.meta, ck["tensors"])
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, best = int(ck.meta["step"]), ck.meta.get("best")
        window = ck.meta.get("log_window", window)
        ckpt.set_rng_state(ck.meta.get("rng"), ck.get("rng"))
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    base_meta = {"job": task.job, "config": dataclasses.asdict(config), "config_class": type(config).__name__,
                 "world_size": world, **task.meta(), **run_provenance()}
    curves = None
    if rank == 0:
        (out / CONFIG_JSON).write_text(json.dumps({k: v for k, v in base_meta.items()}, indent=1, sort_keys=True,
                                                  default=str) + "\n")
        cols = (["step", "epoch", "lr", "elapsed_s", "samples_per_s", "train_loss"]
                + [f"train_{k}" for k in task.train_metric_names] + list(task.val_metric_names))
        curves = _Curves(out, cols, step, options.rerun, config, options.resume)

    n = task.train_size()
    per_rank = config.batch_size // world

    def read(s):
        pos = batch_positions(s, config.batch_size, n)
        pos = _rank_slice(pos, rank * per_rank, per_rank)
        return s, task.read([(e, p) for e, p in pos])

    stop_flag = {"signal": False}

    def _on_term(signum, frame):
        stop_flag["signal"] = True

    old_term = signal.signal(signal.SIGTERM, _on_term) if _main_thread() else None
    bar = None
    if rank == 0 and options.progress:
        from tqdm import tqdm

        bar = tqdm(total=config.max_steps, initial=step, desc=f"train {task.job} {config.model}", unit="step",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    t_window, samples_window = time.perf_counter(), 0
    stopped, val = None, {}
    pre = Prefetcher(read, range(step, config.max_steps), depth=2)

    def save(kind: str, window: dict):
        if rank != 0:
            return
        meta = dict(base_meta, step=step, best=best, val=val, log_window=window, epoch=step * config.batch_size // n)
        tens = task.tensors()
        if kind == LAST:
            ckpt.save_checkpoint(out / LAST, meta, model.state_dict(), opt.state_dict(), ckpt.rng_state(), tens)
        else:
            ckpt.save_checkpoint(out / kind, meta, model.state_dict(), None, None, tens)

    # The logging window's sums stay on the device (no host sync per step); a checkpoint stores them,
    # so a run resumed mid-window writes the same CSV row as an uninterrupted one.
    names = tuple(task.train_metric_names)
    acc = torch.tensor([window["loss"], *[window["metrics"].get(k, 0.0) for k in names]], dtype=torch.float64,
                       device=device)
    count = int(window["count"])

    def window_now() -> dict:  # every rank calls it (an all-reduce under DDP)
        vals = (all_reduce_sum(acc) / world).tolist()
        return {"loss": vals[0], "count": count, "metrics": dict(zip(names, vals[1:]))}

    try:
        net.train()
        for s, raw in pre:
            assert s == step
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, config)
            batch = task.prepare(raw, _step_generator(config.seed, step))
            loss, metrics = task.loss(net, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            step += 1
            samples_window += config.batch_size
            acc += torch.stack([loss.detach().reshape(()), *[metrics[k].detach().reshape(()) for k in names]]).double()
            count += 1
            if on_step is not None and rank == 0:
                on_step(step, float(loss.detach()))
            do_val = step % config.val_every == 0 or step == config.max_steps
            if do_val:
                net.eval()
                with torch.no_grad():
                    val = task.validate(model)
                net.train()
                pv = val.get(task.primary_metric)
                if pv is not None and (best is None or (pv < best["value"] if task.primary_mode == "min" else pv > best["value"])):
                    best = {"step": step, "metric": task.primary_metric, "value": pv}
                    save(BEST, {"loss": 0.0, "count": 0, "metrics": {}})
            is_log = step % config.log_every == 0 or do_val or step == config.max_steps
            if is_log:
                w = window_now()
                if rank == 0:
                    now = time.perf_counter()
                    row = {"step": step, "epoch": step * config.batch_size // n, "lr": _lr_at(step - 1, config),
                           "elapsed_s": round(now - t0, 3),
                           "samples_per_s": round(samples_window / max(now - t_window, 1e-9), 2),
                           "train_loss": w["loss"] / w["count"]}
                    for k in names:
                        row[f"train_{k}"] = w["metrics"][k] / w["count"]
                    if do_val:
                        row.update(val)
                    curves.write(row)
                    t_window, samples_window = now, 0
                    if bar is not None:
                        post = {"loss": f"{row['train_loss']:.4g}"}
                        if val.get(task.primary_metric) is not None:
                            post[task.primary_metric] = f"{val[task.primary_metric]:.4g}"
                        bar.set_postfix(post, refresh=False)
                acc.zero_()
                count = 0
            if bar is not None:
                bar.update(1)
            is_ckpt = step % config.checkpoint_every == 0 or step == config.max_steps
            if options.halt_at_step is not None and step >= options.halt_at_step:
                stopped = "halt"
            elif options.time_limit is not None and time.perf_counter() - t0 >= options.time_limit:
                stopped = "time"
            elif stop_flag["signal"]:
                stopped = "signal"
            if world > 1 and (is_log or is_ckpt):  # every rank stops at the same step
                flag = all_reduce_sum(torch.tensor([1.0 if stopped else 0.0], device=device))
                stopped = stopped or ("signal" if float(flag[0]) > 0 else None)
            elif world > 1 and stopped != "halt":
                stopped = None  # time limit and signals are agreed on at the next log or checkpoint step
            if stopped or is_ckpt:
                w = window_now()
                save(LAST, w)
            if stopped:
                break
        if step >= config.max_steps:
            save(FINAL, {"loss": 0.0, "count": 0, "metrics": {}})
    finally:
        pre.close()
        if bar is not None:
            bar.close()
        if curves is not None:
            curves.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        torch.set_num_threads(threads_before)
    if world > 1:
        torch.distributed.barrier()
    return {"step": step, "stopped": stopped, "best": best, "val": val, "out": str(out)}


def _rank_slice(pos: list[tuple[int, np.ndarray]], start: int, count: int) -> list[tuple[int, np.ndarray]]:
    """Items ``[start, start + count)`` of a global batch given as ``[(epoch, positions)]``."""
    out, seen = [], 0
    for e, p in pos:
        lo, hi = max(start - seen, 0), min(start + count - seen, len(p))
        if hi > lo:
            out.append((e, p[lo:hi]))
        seen += len(p)
    return out


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# the data may move (its id and manifest checksum are checked instead); the schedule may grow
_RESUME_FREE = {"max_steps", "data"}


def _check_same_config(path: Path, stored: dict, config: TrainConfig) -> None:
    now = dataclasses.asdict(config)
    # a field added after the run was made is absent from its stored config: the run had
    # the behaviour of that field's default, so only a value other than the default differs
    defaults = {f.name: f.default for f in dataclasses.fields(config) if f.default is not dataclasses.MISSING}
    was = {k: stored[k] if k in stored else defaults.get(k) for k in now}
    diff = [f"{k}: {was[k]!r} -> {now[k]!r}" for k in now
            if k not in _RESUME_FREE and json.loads(json.dumps(was[k])) != json.loads(json.dumps(now[k]))]
    if diff:
        raise UsageError(f"--resume: the run in {path.parent} was made with another config ({'; '.join(diff)}); "
                         "resume with the same flags (only --max-steps may change) or choose another --out")


# ---------------------------------------------------------------------------- CLI


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, help: dict[str, str],
                         choices: dict[str, tuple] | None = None, skip: tuple[str, ...] = ("job",)) -> None:
    """One kebab-case flag per field of the config dataclass ``cls`` (default None: unset).

    Unset flags take the dataclass default, or on ``--resume`` the checkpoint's value
    (:func:`resolve_config`). Tuple fields are given as comma-separated lists.
    """
    choices = choices or {}
    g = parser.add_argument_group(f"config ({cls.__name__}; stored in every checkpoint)")
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        d = getattr(defaults, f.name)
        kind = _field_parser(f, d)
        shown = ("none: required unless --resume" if d == "" and f.name == "data" else "none" if d == "" else
                 "the model's" if d == () else
                 ",".join(map(str, d)) if isinstance(d, tuple) else d)
        g.add_argument(flag, dest=f.name, type=kind, default=None, choices=choices.get(f.name),
                       metavar="DIR" if f.name == "data" else None, help=f"{help.get(f.name, '')} (default {shown})")


def _field_parser(f, default):
    if isinstance(default, bool):
        return lambda s: s.lower() in ("1", "true", "yes", "on")
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, tuple) or "tuple" in str(f.type):
        return lambda s: tuple(int(v) for v in s.split(",") if v.strip())
    if "int" in str(f.type):
        return int
    return str


def resolve_config(cls: type, args, stored: dict | None = None, **fixed) -> TrainConfig:
    """The config of a run: dataclass defaults, then (on resume) the stored values, then the flags given."""
    values = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
    if stored:
        for k, v in stored.items():
            if k in values:
                values[k] = tuple(v) if isinstance(values[k], tuple) and isinstance(v, list) else v
    for k in values:
        v = getattr(args, k, None)
        if v is not None:
            values[k] = v
    values.update(fixed)
    return cls(**values)


def job_config(cls: type, args, resume_from: Path | None, job: str, data_hint: str) -> TrainConfig:
    """A job's ``config_from_args``: :func:`resolve_config` over the checkpoint's stored config
    (on ``--resume``) and the flags; ``--data`` is required unless resuming (``data_hint`` says
    what it must be), and is stored as an absolute path."""
    stored = None
    if resume_from is not None and Path(resume_from).exists():
        stored = ckpt.load_checkpoint(resume_from, job=job).meta["config"]
    if getattr(args, "data", None) is None and stored is None:
        raise UsageError(f"--data DIR is required ({data_hint})")
    config = resolve_config(cls, args, stored, job=job)
    config.data = str(Path(config.data).resolve())
    config.channels = tuple(config.channels)
    return config


#: job name -> module providing TRAIN_CONFIG (its TrainConfig subclass), add_train_arguments(parser),
#: config_from_args(args, resume_from), make_task() and summary(result, config) -> str.
#: The hang job adds its entry here.
JOBS = {"dynamics": "warp_sdf.training.dynamics", "hang": "warp_sdf.training.hang"}


def _job_module(subcommand: str):
    import importlib

    if subcommand not in JOBS:
        raise UsageError(f"warp-sdf train {subcommand}: no such job here (jobs: {', '.join(sorted(JOBS))})")
    return importlib.import_module(JOBS[subcommand])


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    """Arguments of ``warp-sdf train <subcommand>``: the job's config flags, then run control."""
    _job_module(subcommand).add_train_arguments(parser)
    g = parser.add_argument_group("run control (not part of the config; may change on --resume)")
    g.add_argument("--out", required=True, metavar="RUN", help="run directory (checkpoints, curves.csv, train.rrd)")
    g.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda or cuda:N")
    g.add_argument("--resume", action="store_true", help="continue RUN/last.pt exactly")
    g.add_argument("--halt-at-step", type=int, default=None, metavar="N",
                   help="stop after step N with a checkpoint, as if killed (time-sliced runs; resume later)")
    g.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop with a checkpoint after this many seconds (resume later)")
    g.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--no-rerun", action="store_true", help="do not write RUN/train.rrd")


def options_from_args(args) -> RunOptions:
    return RunOptions(out=args.out, device=args.device, resume=args.resume, halt_at_step=args.halt_at_step,
                      time_limit=args.time_limit, progress=not args.no_progress, rerun=not args.no_rerun,
                      threads=args.threads)


def run(args) -> int:
    """Entry point of ``warp-sdf train <subcommand>``; returns the exit code."""
    job = _job_module(args.subcommand)
    options = options_from_args(args)
    config = job.config_from_args(args, resume_from=Path(options.out) / LAST if options.resume else None)
    try:
        res = train(job.make_task(), config, options)
        if distributed_env()[0] == 0:
            state = {None: "done", "halt": "halted (continue with --resume)",
                     "time": "time limit reached (continue with --resume)",
                     "signal": "stopped by a signal (continue with --resume)"}[res["stopped"]]
            print(f"train {args.subcommand} {config.model}: step {res['step']}/{config.max_steps} {state}; "
                  f"{job.summary(res, config)}; {res['out']}")
    finally:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return 0
