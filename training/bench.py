"""``warp-sdf bench train``: training throughput and where its time goes.

For each device, on batches of a real dataset through the job's own task (the same
read, render and step code as ``warp-sdf train``):

* serial phases, each timed alone (CUDA synchronised around it), median over steps:
  ``read`` (numpy gather from the shards, CPU), ``render`` (``ws.transform`` of the
  observations on the device, plus the representation), ``step`` (forward, backward,
  AdamW update);
* the pipelined loop as ``train`` runs it (reading one batch ahead in a thread):
  samples per second over the timed steps.

``render_share`` = render / (render + step), the share of the main thread's work that
is rendering; ``read_hidden`` says whether reading is shorter than the main thread's
work and so is hidden by the prefetch thread. A benchmark, not a test: it never
asserts on time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from warp_sdf.errors import UsageError
from warp_sdf.training.data import Prefetcher, batch_positions

__all__ = ["bench_train", "add_arguments", "run"]


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def bench_train(data: str, devices: list[str], model: str = "flow", batch_size: int = 16, steps: int = 10,
                warmup: int = 2, job: str = "dynamics", channels: tuple = (), overrides: dict | None = None) -> dict:
    """Time the training step's phases on each device (see the module docstring).

    Args:
        data: dataset directory of the job.
        devices: e.g. ``["cpu", "cuda"]``.
        model: model kind.
        batch_size: samples per step.
        steps: timed steps per measurement.
        warmup: untimed steps first (kernel compilation, allocator).
        job: ``"dynamics"`` (the hang job registers in :data:`warp_sdf.training.train.JOBS`).
        channels: network widths (empty: the default).
        overrides: further fields of the job's config (e.g. ``grid_shape``, ``truncation``).
    Returns:
        JSON-able result.
    """
    from warp_sdf.training.train import _job_module, resolve_device, run_provenance

    mod = _job_module(job)
    results = []
    for name in devices:
        dev = resolve_device(name)
        config = mod.TRAIN_CONFIG(data=str(Path(data).resolve()), model=model, batch_size=batch_size, channels=tuple(channels),
                                  val_fraction=0.0, **(overrides or {}))
        task = mod.make_task()
        torch.manual_seed(0)
        task.setup(config, dev, 0, 1)
        net = task.build_model().to(dev)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
        n = task.train_size()
        gen = torch.Generator().manual_seed(0)

        def one(s, phases):
            t0 = time.perf_counter()
            raw = task.read(batch_positions(s, batch_size, n))
            t1 = time.perf_counter()
            batch = task.prepare(raw, gen)
            _sync(dev)
            t2 = time.perf_counter()
            loss, _ = task.loss(net, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            _sync(dev)
            t3 = time.perf_counter()
            if phases is not None:
                phases["read"].append(t1 - t0)
                phases["render"].append(t2 - t1)
                phases["step"].append(t3 - t2)

        for s in range(warmup):
            one(s, None)
        phases = {"read": [], "render": [], "step": []}
        for s in range(warmup, warmup + steps):
            one(s, phases)
        med = {k: statistics.median(v) * 1e3 for k, v in phases.items()}

        def read(s):
            return task.read(batch_positions(s, batch_size, n))

        start = warmup + steps
        pre = Prefetcher(read, range(start, start + steps + 1), depth=2)
        it = iter(pre)
        next(it)  # the first read is not overlapped with anything
        _sync(dev)
        t0 = time.perf_counter()
        for raw in it:
            batch = task.prepare(raw, gen)
            loss, _ = task.loss(net, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        _sync(dev)
        wall = time.perf_counter() - t0
        pre.close()
        main = med["render"] + med["step"]
        results.append({
            "device": str(dev),
            "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
            "torch_threads": torch.get_num_threads(),
            "read_ms": med["read"], "render_ms": med["render"], "step_ms": med["step"],
            "serial_samples_per_s": batch_size / ((med["read"] + main) / 1e3),
            "pipelined_samples_per_s": batch_size * steps / wall,
            "render_share": med["render"] / main if main > 0 else None,
            "read_hidden": med["read"] < main,
        })
    spec = task.meta().get("model_spec", {})
    return {"task": f"bench train {job}", "data": str(Path(data).resolve()), "model": model,
            "overrides": dict(overrides or {}), "model_spec": spec,
            "parameters": spec.get("parameters"), "grid": spec.get("grid"), "batch_size": batch_size,
            "steps": steps, "warmup": warmup, "results": results, **run_provenance()}


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    """Arguments of ``warp-sdf bench train``."""
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset of the job (push for dynamics)")
    parser.add_argument("--json", required=True, metavar="OUT", help="write the result here")
    parser.add_argument("--job", default="dynamics", help="which training job (dynamics)")
    parser.add_argument("--model", default="flow", help="model kind")
    parser.add_argument("--device", default="all",
                        help="comma-separated devices, or 'all' (cpu, and cuda when present)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10, help="timed steps")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    parser.add_argument("--channels", default="", help="network widths, comma-separated (empty: default)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="another field of the job's training config, as `warp-sdf train JOB` takes it "
                             "(e.g. grid_shape=70,70 or truncation=0.02); repeatable")


def _overrides(job: str, items: list[str]) -> dict:
    """``--set FIELD=VALUE`` items as typed config fields of the job (tuples comma-separated)."""
    import dataclasses

    from warp_sdf.training.train import _field_parser, _job_module

    cls = _job_module(job).TRAIN_CONFIG
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise UsageError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        if key in ("data", "model", "batch_size", "channels"):
            raise UsageError(f"--set {key}: use --{key.replace('_', '-')}")
        default = fields[key].default
        try:
            # the flag parser of `warp-sdf train` (add_config_arguments); a boolean must also read as one
            if isinstance(default, bool) and value.lower() not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                raise ValueError(value)
            out[key] = _field_parser(fields[key], default)(value)
        except ValueError:
            raise UsageError(f"--set {item!r}: {value!r} is not a value of {key} (default {default!r})") from None
    return out


def run(args) -> int:
    """Entry point of ``warp-sdf bench train``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) if args.device == "all" else \
        [d.strip() for d in args.device.split(",") if d.strip()]
    if args.steps < 1 or args.batch_size < 1:
        raise UsageError("--steps and --batch-size must be >= 1")
    channels = tuple(int(c) for c in args.channels.split(",") if c.strip())
    res = bench_train(args.data, devices, model=args.model, batch_size=args.batch_size, steps=args.steps,
                      warmup=args.warmup, job=args.job, channels=channels, overrides=_overrides(args.job, args.set))
    from warp_sdf.sim.storage import atomic_write_bytes

    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, (json.dumps(res, indent=1, allow_nan=False) + "\n").encode())
    print(f"bench train {args.job} {args.model}: batch {args.batch_size}, {res['parameters']} parameters, "
          f"grid {res['grid']['shape'] if res.get('grid') else '?'}")
    print(f"{'device':<24} {'read ms':>8} {'render ms':>10} {'step ms':>8} {'render %':>9} "
          f"{'samples/s serial':>17} {'pipelined':>10}")
    for r in res["results"]:
        print(f"{r['device_name'][:24]:<24} {r['read_ms']:8.1f} {r['render_ms']:10.1f} {r['step_ms']:8.1f} "
              f"{100 * r['render_share']:8.1f}% {r['serial_samples_per_s']:17.1f} {r['pipelined_samples_per_s']:10.1f}")
    print(f"wrote {out}")
    return 0
