"""Re-execute an evaluation's chosen plans in this machine's Newton: does the check reproduce?

``eval push-plan`` checks each plan open loop in Newton (CPU device) in the process that planned it and keeps
the pusher path, the coverage and the simulated final pose in its row. This script runs the same check
(:func:`warp_sdf.sim.check.check_push_plan`, the scene rebuilt from the row's settings) on the row's pusher path
here and compares. Rows made on this machine reproduce to well under a point; a difference says the two
machines' Newton executions differ (a package version, a build), which any number compared across them
inherits.

    python scripts/recheck_newton.py --rows docs/fig3/h100/flow140_l_shape.json.scenes.jsonl \
        --out docs/fig3/h100/recheck/flow140_l_shape.jsonl
    python scripts/recheck_newton.py --out ... --analyse

On a card, ``--plan-first I --device cuda`` first plans and checks scene I in this process as ``eval push-plan
--device cuda`` does (the rows' settings and model), then re-executes the rows: whether the check depends on what
the process did before it (a CUDA planner beside Newton on the CPU) or on the machine (run it also with
``CUDA_VISIBLE_DEVICES=`` and no ``--plan-first``).

One JSON line per scene (resumable): the row's and this machine's coverage and final pose, and where they part.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def _rows(path: Path) -> list:
    """The JSON rows of ``path`` (the evaluation's reader: a line cut by an interruption is skipped)."""
    from warp_sdf.planning._runner import read_rows

    return [r for _, r in read_rows(path)]


def recheck_row(r: dict) -> dict:
    """The row's plan executed here: coverage, final pose and the pose difference to the row's."""
    from warp_sdf.planning.evaluate import eval_scene
    from warp_sdf.planning.push import PushConfig
    from warp_sdf.sim import check as sim_check

    settings = r["settings"]
    scene = eval_scene(settings, r["index"])
    dt = float(settings.get("dt") or PushConfig().dt)  # the planner's control step (the rows keep it if not 0.1 s)
    t0 = time.perf_counter()
    res = sim_check.check_push_plan(scene.check_dict(), np.asarray(r["pusher_xy"], dtype=np.float64),
                                    pusher_xy0=scene.pusher_xy0, dt=dt)
    a, b = np.asarray(r["simulated_final_pose"], dtype=np.float64), np.asarray(res.final_pose, dtype=np.float64)
    dth = (b[2] - a[2] + math.pi) % (2 * math.pi) - math.pi
    return {"index": int(r["index"]), "kind": r.get("kind"), "coverage_row": float(r["coverage"]),
            "coverage_here": float(res.coverage), "pose_row": a.tolist(), "pose_here": b.tolist(),
            "pose_mm": 1000.0 * float(np.hypot(*(b[:2] - a[:2]))), "pose_rad": abs(float(dth)),
            "model_coverage": r.get("rollout_coverage"), "seconds": time.perf_counter() - t0}


def plan_first(r: dict, device: str) -> dict:
    """Plan and check the row's scene in this process, as the evaluation's worker does (its settings, model and
    device): the check's coverage and final pose against the row's."""
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.evaluate import eval_scene, scene_config
    from warp_sdf.planning.pipeline import plan_and_check

    settings = dict(r["settings"])
    scene = eval_scene(settings, r["index"])
    dyn = load_model(settings.get("model"), device)
    out = plan_and_check(scene, dyn, scene_config(settings, dyn), model=dyn.describe(), device=device)
    return {"index": int(r["index"]), "device": device, "coverage_row": float(r["coverage"]),
            "coverage_planned_here": float(out.coverage), "pose_row": list(r["simulated_final_pose"]),
            "pose_planned_here": [float(v) for v in out.check.final_pose],
            "same_path": bool(np.shape(out.plan.pusher_xy) == np.shape(r["pusher_xy"]) and
                              float(np.abs(np.asarray(out.plan.pusher_xy) - np.asarray(r["pusher_xy"])).max()) <= 1e-5)}


WARM_STEPS = ("kernels", "model", "backward")


def warm(step: str, settings: dict, device: str) -> str:
    """One piece of what a planner does on ``device`` before its check, alone (to bisect which piece changes the
    check): ``kernels``: the transform and collision kernels forward and backward; ``model``: the rows' model
    loaded there and run forward; ``backward``: the model forward and backward through the transform kernel, as the
    planner's inner step."""
    import torch

    import warp_sdf as ws
    from warp_sdf.planning.commands import load_model

    if step not in WARM_STEPS:
        raise ValueError(f"unknown warm step {step!r} (one of {', '.join(WARM_STEPS)})")
    grid = ws.Grid((-0.35, -0.35), (0.35, 0.35), (140, 140))
    dyn = None if step == "kernels" else load_model(settings.get("model"), device)
    g = dyn.grid if dyn is not None else grid
    x = torch.linspace(g.lo[0], g.hi[0], g.shape[0], device=device)
    y = torch.linspace(g.lo[1], g.hi[1], g.shape[1], device=device)
    disc = (torch.stack(torch.meshgrid(x, y, indexing="ij"), -1).norm(dim=-1) - 0.05).float()
    q = torch.tensor([[0.01, 0.02, 0.3], [0.03, -0.01, -0.2]], device=device, requires_grad=True)
    moved = ws.transform(disc, g, q)
    if step == "kernels":
        loss = ws.collision(moved, moved.flip(0), g).sum()
    elif step == "model":
        with torch.no_grad():
            loss = dyn(moved.detach(), moved.detach(), moved.detach()).sum()
        return f"model forward on {device}: {float(loss):.4g}"
    else:
        loss = dyn(moved, moved, moved.flip(0)).square().mean()
    loss.backward()
    return f"{step} on {device}: loss {float(loss.detach()):.4g}, |grad| {float(q.grad.norm()):.4g}"


def process_state() -> dict:
    """What of this process could change a CPU execution: the CPU's denormal handling (a library loaded with
    fast-math sets flush-to-zero for the whole process), Warp's default device and mode, torch's threads."""
    import torch
    import warp as wp

    tiny = np.array([1e-39], dtype=np.float32)
    return {"denormals_kept": bool((tiny * np.float32(1.0))[0] != 0.0), "warp_device": str(wp.get_device()),
            "warp_mode": wp.config.mode, "torch_threads": torch.get_num_threads()}


def summarise(rows: list) -> str:
    """A markdown table: the row's check against this machine's, per summary statistic."""
    if not rows:
        return "no rows"
    c0 = np.array([r["coverage_row"] for r in rows])
    c1 = np.array([r["coverage_here"] for r in rows])
    mm = np.array([r["pose_mm"] for r in rows])
    rad = np.array([r["pose_rad"] for r in rows])
    lines = ["| check | scenes | median | mean | >= 95 % | < 90 % |", "|---|---:|---:|---:|---:|---:|"]
    for name, c in (("the row's (where it was planned)", c0), ("this machine's", c1)):
        lines.append(f"| {name} | {len(c)} | {100 * np.median(c):.1f} % | {100 * c.mean():.1f} % | "
                     f"{int((c >= 0.95).sum())} | {int((c < 0.9).sum())} |")
    agree = int((np.abs(c1 - c0) <= 0.01).sum())
    lines.append("")
    lines.append(f"coverage within 1 point: {agree} of {len(c0)}; higher here {int((c1 > c0 + 0.01).sum())}, lower "
                 f"{int((c1 < c0 - 0.01).sum())}; final pose apart: median {np.median(mm):.1f} mm / "
                 f"{np.median(rad):.3f} rad, max {mm.max():.1f} mm / {rad.max():.3f} rad; "
                 f"within 1 mm and 0.01 rad: {int(((mm <= 1.0) & (rad <= 0.01)).sum())}")
    return "\n".join(lines)


def paired(rows: list, other: list, name: str) -> str:
    """This machine's coverages of two rechecks paired by scene (e.g. a planner and its ablation): better / worse
    by more than a point, and the two-sided sign test."""
    from math import comb

    b = {r["index"]: r["coverage_here"] for r in other}
    pairs = [(r["coverage_here"], b[r["index"]]) for r in rows if r["index"] in b]
    if not pairs:
        return f"no scene in common with {name}"
    a, c = np.array(pairs).T
    hi, lo = int((a > c + 0.01).sum()), int((a < c - 0.01).sum())
    n, k = hi + lo, min(hi, lo)
    p = min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n) if n else 1.0
    return (f"paired with {name} on {len(pairs)} scenes: medians {100 * np.median(a):.1f} / {100 * np.median(c):.1f} %, "
            f"means {100 * a.mean():.1f} / {100 * c.mean():.1f} %; higher on {hi}, lower on {lo} (sign test p = {p:.3g})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=Path, help="an eval push-plan OUT.scenes.jsonl (not needed with --analyse)")
    ap.add_argument("--out", required=True, type=Path, help="the recheck's rows (JSON lines, resumable)")
    ap.add_argument("--indices", default=None, help="only these scene indices (comma-separated)")
    ap.add_argument("--analyse", action="store_true", help="only summarise --out")
    ap.add_argument("--pair", default=None, type=Path, metavar="OTHER",
                    help="with --analyse: pair this machine's coverages with another recheck's, scene by scene")
    ap.add_argument("--plan-first", type=int, default=None, metavar="I",
                    help="first plan and check scene I in this process (its row's settings), then re-execute")
    ap.add_argument("--warm", choices=WARM_STEPS, default=None,
                    help="first run one piece of the planner on --device (see warm()), then re-execute")
    ap.add_argument("--device", default="cpu", help="the planner's torch device for --plan-first and --warm")
    args = ap.parse_args(argv)
    if args.analyse:
        rows = _rows(args.out)
        print(summarise(rows))
        if args.pair is not None:
            print(paired(rows, _rows(args.pair), args.pair.name))
        return 0
    if args.rows is None:
        ap.error("--rows is needed unless --analyse")
    if not args.rows.exists():
        print(f"error: no rows at {args.rows}", file=sys.stderr)
        return 2
    rows = {r["index"]: r for r in _rows(args.rows)}
    todo = sorted(i for i, r in rows.items() if "error" not in r and "pusher_xy" in r)
    if args.indices:
        keep = {int(t) for t in args.indices.split(",")}
        todo = [i for i in todo if i in keep]
    done = {r["index"] for r in _rows(args.out)} if args.out.exists() else set()
    todo = [i for i in todo if i not in done]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.warm is not None:
        print(warm(args.warm, dict(next(iter(rows.values()))["settings"]), args.device), file=sys.stderr, flush=True)
    if args.plan_first is not None:
        if args.plan_first not in rows:
            print(f"error: no row for scene {args.plan_first} in {args.rows}", file=sys.stderr)
            return 2
        first = plan_first(rows[args.plan_first], args.device)
        print(json.dumps(first), flush=True)
    from warp_sdf.sim.check import newton_probe

    print(f"process state: {json.dumps(process_state())}", file=sys.stderr, flush=True)
    probe = newton_probe()
    theirs = {tuple(r["newton_probe"]) for r in rows.values() if r.get("newton_probe")}
    print(f"this machine's Newton probe {probe}; the rows' {sorted(theirs) if theirs else 'none (rows before the probe)'}"
          + ("" if not theirs else ": the same" if theirs == {tuple(probe)} else ": DIFFERENT"), file=sys.stderr)
    print(f"{len(todo)} plan(s) to re-execute ({len(done)} in {args.out})", file=sys.stderr)
    for n, i in enumerate(todo, 1):
        out = recheck_row(rows[i])
        with args.out.open("a") as f:
            f.write(json.dumps(out) + "\n")
        print(f"  [{n}/{len(todo)}] scene {i}: row {100 * out['coverage_row']:.1f} %, here "
              f"{100 * out['coverage_here']:.1f} %, poses {out['pose_mm']:.1f} mm / {out['pose_rad']:.3f} rad apart",
              file=sys.stderr, flush=True)
    print(summarise(_rows(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
