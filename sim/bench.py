"""``warp-sdf bench sim``: simulated scene-seconds per wall-second in Newton (CPU device).

For pushing and for drop tests, at several world counts (default 1, 16, 256, 1024), in one
process and in several processes at once (default: one per core), it builds the scenes
the data generation builds (a fresh shape per pushing scene; one mug / hook pair per 20
drop poses, as in the hang dataset), simulates them with the tasks' physics
(:meth:`~warp_sdf.sim.tasks.PushTask.scene_config`, :meth:`~warp_sdf.sim.tasks.HangTask.scene_config`),
and reports build time, stepping time and scene-seconds per wall-second (including the
build). It prints a table, writes JSON, and never asserts on time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import time

import numpy as np

__all__ = ["add_arguments", "run", "bench_push", "bench_hang"]

PAPER_PUSH_SCENES = 14975
PAPER_HANG_DROPS = 2150 * 20


def add_arguments(parser: argparse.ArgumentParser, subcommand: str | None = None) -> None:
    """Flags of ``warp-sdf bench sim``."""
    parser.add_argument("--json", required=True, help="output JSON file")
    parser.add_argument("--worlds", default="1,16,256,1024", help="comma-separated world counts")
    parser.add_argument("--processes", default=None,
                        help="comma-separated process counts (default: 1 and the number of cores)")
    parser.add_argument("--push-steps", type=int, default=20, help="control steps per push episode (of the push task's dt)")
    parser.add_argument("--push-episode-s", type=float, default=6.0,
                        help="assumed mean push-episode length for the paper-scale estimate [s]")
    parser.add_argument("--tasks", default="push,hang", help="push, hang or both")
    parser.add_argument("--seed", type=int, default=0)


def _push_inputs(n: int, seed: int, steps: int):
    from warp_sdf.sim import shapes as S

    rng = np.random.default_rng(seed)
    shapes = [S.sample_push_shape(rng) for _ in range(n)]
    radii = np.array([S.sample_pusher_radius(rng) for _ in range(n)])
    poses0 = np.column_stack([rng.uniform(-0.15, 0.15, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    ang = rng.uniform(-np.pi, np.pi, n)
    start = poses0[:, :2] + 0.12 * np.column_stack([np.cos(ang), np.sin(ang)])
    aim = poses0[:, :2] + rng.normal(scale=0.02, size=(n, 2))
    d = (aim - start) / np.linalg.norm(aim - start, axis=1, keepdims=True)
    speed = rng.uniform(0.05, 0.2, n)
    from warp_sdf.sim.tasks import PushTask

    path = start[:, None] + (PushTask().dt * speed[:, None, None] * np.arange(1, steps + 1)[None, :, None]) * d[:, None]
    return shapes, radii, path, poses0, start


def bench_push(n: int, seed: int = 0, steps: int = 20) -> dict:
    """Time ``n`` pushing worlds for ``steps`` control steps; returns timings [s]."""
    from warp_sdf.sim.scenes import PushBatch
    from warp_sdf.sim.tasks import PushTask

    cfg = PushTask().scene_config()
    shapes, radii, path, poses0, start = _push_inputs(n, seed, steps)
    t0 = time.perf_counter()
    batch = PushBatch(shapes, radii, poses0, start, cfg)
    t1 = time.perf_counter()
    _, touch = batch.run(path)
    t2 = time.perf_counter()
    scene_s = n * steps * cfg.dt
    return {"worlds": n, "scene_s": scene_s, "build_s": t1 - t0, "step_s": t2 - t1,
            "contact_fraction": float(touch.mean()), "sim_dt": cfg.sim_dt, "substeps": cfg.substeps}


def _hang_inputs(n: int, seed: int, poses_per_scene: int = 20):
    from warp_sdf.sim import shapes as S

    rng = np.random.default_rng(seed)
    pairs = max(1, n // poses_per_scene)
    mugs = [S.sample_mug(rng) for _ in range(pairs)]
    hooks = [S.sample_hook(rng) for _ in range(pairs)]
    ml, hl, poses = [], [], []
    for i in range(n):
        k = i % pairs
        lo, hi = hooks[k].pose_region()
        q = rng.normal(size=4)
        ml.append(mugs[k])
        hl.append(hooks[k])
        poses.append(np.r_[rng.uniform(lo, hi), q / np.linalg.norm(q)])
    return ml, hl, np.array(poses)


def bench_hang(n: int, seed: int = 0) -> dict:
    """Time ``n`` drop tests (one mug / hook pair per 20 poses); returns timings [s]."""
    from warp_sdf.sim.scenes import hang_tests
    from warp_sdf.sim.tasks import HangTask

    cfg = HangTask().scene_config()
    ml, hl, poses = _hang_inputs(n, seed)
    t0 = time.perf_counter()
    res = hang_tests(ml, hl, poses, config=cfg)
    t1 = time.perf_counter()
    # build time measured separately on a zero-length run of the same scenes
    from dataclasses import replace

    tb = time.perf_counter()
    hang_tests(ml, hl, poses, config=replace(cfg, settle_time=cfg.sim_dt))
    build = time.perf_counter() - tb
    # (a batch whose mugs are all decided early, e.g. one world, can finish within the
    # noise of the build estimate: the difference is clamped at zero)
    # scene-seconds: the simulated time each drop needed until its outcome was decided (at rest, on
    # the ground, or the time limit), not the limit itself
    return {"worlds": n, "scene_s": float(np.sum(res.time)), "build_s": build,
            "step_s": max(0.0, (t1 - t0) - build), "total_s": t1 - t0, "success_fraction": float(res.success.mean()),
            "collision_free_fraction": float(res.start_collision_free.mean()), "sim_dt": cfg.sim_dt,
            "settle_time": cfg.settle_time, "mean_decision_s": float(np.mean(res.time))}


def _worker(task, n, seed, steps, barrier, queue):
    os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.getcwd(), ".warp_cache"))
    import warp as wp

    wp.config.quiet = True
    wp.init()
    # warm up: compile / load the kernels outside the timed region
    if task == "push":
        bench_push(1, seed + 999, 1)
    else:
        bench_hang(1, seed + 999)
    barrier.wait()
    t0 = time.perf_counter()
    out = bench_push(n, seed, steps) if task == "push" else bench_hang(n, seed)
    out["wall_s"] = time.perf_counter() - t0
    queue.put(out)


def _run_parallel(task: str, n: int, procs: int, seed: int, steps: int) -> dict:
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(procs)
    queue = ctx.Queue()
    ps = [ctx.Process(target=_worker, args=(task, n, seed + 17 * k, steps, barrier, queue)) for k in range(procs)]
    for p in ps:
        p.start()
    outs = [queue.get() for _ in ps]
    for p in ps:
        p.join()
    wall = max(o["wall_s"] for o in outs)
    scene_s = sum(o["scene_s"] for o in outs)
    return {"task": task, "worlds": n, "processes": procs, "scene_s": scene_s, "wall_s": wall,
            "build_s": max(o["build_s"] for o in outs), "step_s": max(o["step_s"] for o in outs),
            "scene_s_per_wall_s": scene_s / wall}


def _git_commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True,
                                       stderr=subprocess.DEVNULL).strip()
    except Exception:  # noqa: BLE001  (no git: report unknown)
        return "unknown"


def run(args) -> int:
    """Run the benchmark, print the table and write ``args.json``."""
    worlds = [int(v) for v in str(args.worlds).split(",") if v]
    cores = os.cpu_count() or 1
    procs = [int(v) for v in args.processes.split(",")] if args.processes else sorted({1, cores})
    tasks = [t for t in str(args.tasks).split(",") if t]
    for t in tasks:
        if t not in ("push", "hang"):
            raise ValueError(f"--tasks must name push and/or hang, got {t!r}")
    rows = []
    if hasattr(os, "getloadavg"):
        print(f"load average before: {os.getloadavg()} on {cores} cores (other work skews the numbers)", flush=True)
    for task in tasks:
        for n in worlds:
            for p in procs:
                row = _run_parallel(task, n, p, args.seed, args.push_steps)
                rows.append(row)
                print(f"{task:5s} worlds={n:5d} procs={p} build={row['build_s']:7.2f}s step={row['step_s']:7.2f}s "
                      f"scene-s/wall-s={row['scene_s_per_wall_s']:9.1f}", flush=True)
    from dataclasses import asdict

    from warp_sdf.sim.tasks import HangTask, PushTask

    push_cfg, hang_cfg = PushTask().scene_config(), HangTask().scene_config()
    if "hang" in tasks:
        print("hang rows: uniform random drops, each simulated until its outcome is decided (at rest, on the "
              "ground, or the time limit)", flush=True)
    estimates = {}
    for task, count in (("push", PAPER_PUSH_SCENES), ("hang", PAPER_HANG_DROPS)):
        cand = [r for r in rows if r["task"] == task]
        if cand:
            best = max(cand, key=lambda r: r["scene_s_per_wall_s"])
            # push: an assumed episode length; hang: the mean simulated time a drop needed in the best row
            per = args.push_episode_s if task == "push" else best["scene_s"] / (best["worlds"] * best["processes"])
            estimates[task] = {"scenes": count, "scene_s_each": per, "best_row": best,
                               "estimated_wall_s": count * per / best["scene_s_per_wall_s"]}
    print()
    print(f"{'task':5s} {'worlds':>6s} {'procs':>5s} {'build s':>8s} {'step s':>8s} {'scene-s/wall-s':>15s}")
    for r in rows:
        print(f"{r['task']:5s} {r['worlds']:6d} {r['processes']:5d} {r['build_s']:8.2f} {r['step_s']:8.2f} "
              f"{r['scene_s_per_wall_s']:15.1f}")
    for task, e in estimates.items():
        print(f"paper-scale {task}: {e['scenes']} x {e['scene_s_each']:.1f} s -> "
              f"{e['estimated_wall_s'] / 60:.1f} min at {e['best_row']['scene_s_per_wall_s']:.0f} scene-s/wall-s")
    out = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": cores,
                    "python": sys.version.split()[0],
                    "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "commit": _git_commit(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "push_task": asdict(PushTask()),
        "hang_task": asdict(HangTask()),
        "push_config": asdict(push_cfg),
        "hang_config": asdict(hang_cfg),
        "push_steps": args.push_steps,
        "rows": rows,
        "estimates": estimates,
    }
    from warp_sdf.sim.storage import write_json

    write_json(args.json, out)  # strict JSON: NaN written as null
    return 0
