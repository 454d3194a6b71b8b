"""Where a warm push scene's planning time goes, by function: one scene planned first (compiles, first captures,
imports), then a second one under cProfile; prints the planner functions' cumulative seconds and the top functions
by own time, and writes the table as JSON.

Usage: python3 tools/perf/plan_profile.py [--device cuda] [--cuda-graph solver|shoot|all] [--model NAME]
                                          [--select rollout|violation] [--shoot N] [--seed S] [--index I]
                                          [--kind box|l_shape] [--warm-index I] [--json OUT]
(the scene options as plan_op_count.py; --warm-index: the scene planned first, default index + 1)

On a card with CUDA graphs, the functions on the stack while a graph is captured (plan_push, the node, the
problem's solve, shoot_push) come out with 0 calls: cProfile (Python 3.12, H100 2026-12-25) loses them; the
functions called below them are counted.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time

#: (label, file suffix, function name): the planner's stages whose cumulative time is reported
STAGES = (
    ("plan_push", "planning/search.py", "plan_push"),
    ("node", "planning/push.py", "solve_push_node"),
    ("build problems", "planning/push.py", "build_push_problem"),
    ("solves", "planning/problem.py", "solve"),
    ("solver graph: capture + check", "planning/solver.py", "_capture"),
    ("solver: eager fixed-shape steps", "planning/solver.py", "masked_step"),
    ("graph_bytes_per_row", "planning/problem.py", "graph_bytes_per_row"),
    ("shoot_push", "planning/push.py", "shoot_push"),
    ("shooting graph", "planning/push.py", "_graphed_step"),
    ("rollout_push", "planning/push.py", "rollout_push"),
    ("fit_se2", "planning/problem.py", "fit_se2"),
    ("network calls", "planning/models.py", "__call__"),
    ("Warp launches", "warp_sdf/_warp.py", "launch"),
    ("torch.cuda.empty_cache", "torch/cuda/memory.py", "empty_cache"),
    ("torch.cuda.synchronize", "torch/cuda/__init__.py", "synchronize"),
)


def main(argv=None) -> int:
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from _planscene import add_scene_arguments, select_and_shoot

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, threads=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cuda-graph", default=None, choices=["solver", "shoot", "all"])
    ap.add_argument("--warm-index", type=int, default=None)
    args = ap.parse_args(argv)

    import torch

    from warp_sdf.planning.commands import CUDA_GRAPH_PARTS, load_model
    from warp_sdf.planning.pipeline import config_for
    from warp_sdf.planning.scenes import sample_push_scene
    from warp_sdf.planning.search import plan_push

    torch.set_num_threads(args.threads)
    select, shoot = select_and_shoot(args)
    graph_shoot, graph_solver = CUDA_GRAPH_PARTS[args.cuda_graph] if args.cuda_graph else (False, False)
    dyn = load_model(args.model, args.device)
    cfg = config_for(dyn, select=select, shoot_iterations=int(shoot), cuda_graph=graph_shoot, solver_graph=graph_solver)
    cuda = args.device.startswith("cuda")

    def plan(index, kind):
        scene = sample_push_scene(args.seed, index, kind=kind)
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = plan_push(scene, dyn, cfg, device=args.device)
        if cuda:
            torch.cuda.synchronize()
        return out, time.perf_counter() - t0

    warm = args.warm_index if args.warm_index is not None else args.index + 1
    _, warm_s = plan(warm, "l_shape" if args.kind == "box" else "box")
    prof = cProfile.Profile()
    prof.enable()
    result, wall = plan(args.index, args.kind)
    prof.disable()
    stats = pstats.Stats(prof)
    rows = []
    for label, suffix, name in STAGES:
        calls = cum = 0.0
        for (file, _, func), (cc, nc, tt, ct, _) in stats.stats.items():
            if func == name and file.replace("\\", "/").endswith(suffix):
                calls += nc
                cum += ct
        rows.append({"stage": label, "calls": int(calls), "cumulative_s": cum})
    print(f"warm-up scene {warm}: {warm_s:.1f} s; profiled scene {args.index} ({args.kind}): {wall:.1f} s under "
          f"cProfile, {result.verdict}")
    print(f"{'stage':<34}{'calls':>8}{'cum s':>9}")
    for r in rows:
        print(f"{r['stage']:<34}{r['calls']:>8}{r['cumulative_s']:>9.2f}")
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
    top = buf.getvalue()
    print(top[top.find("ncalls"):])
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": args.device, "cuda_graph": args.cuda_graph, "select": select, "shoot": shoot,
                       "seed": args.seed, "index": args.index, "kind": args.kind, "wall_s": wall,
                       "warm_s": warm_s, "stages": rows, "top_by_own_time": top}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
