"""``warp-sdf bench plan``: wall time to plan one push (or hang) scene (all its problems) and where it goes.

    warp-sdf bench plan --json OUT [--task push|hang] [--device cpu[,cuda]] [--scenes N] [--seed S] [--model M]
        [--jacobian auto|groups|replicated]

Plans scenes ``0 .. N-1`` of the evaluation stream ``S`` (box and L-shape alternately)
with the default planning model, per device, and splits each scene's time into the
network (H_F's forward passes, rendering on the model's grid included), the analytic
kernels (collision, contact, goal, step terms), the backward passes (the Jacobians; the
network's backward dominates them), the open-loop rollout check and the solver's own
work (linear algebra, bookkeeping). Planning only (no Newton execution): the benchmark
is the planner. ``--jacobian`` picks how the solver takes its Jacobians
(:attr:`~warp_sdf.planning.push.PushConfig.jacobian`); with ``replicated`` the Jacobian's
own forward pass (the network's included) counts as backward. A table and JSON; the
numbers go to docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from warp_sdf.errors import UsageError

__all__ = ["add_arguments", "run", "bench_plan"]


def _split(plan) -> dict:
    keys = ("learned_forward_s", "analytic_forward_s", "backward_s", "solver_s", "step_s", "rollout_s", "shoot_s",
            "seconds", "evaluations", "backward_passes")
    out = {k: 0.0 for k in keys}
    for node in plan.nodes:
        t = node["timing"]
        for k in keys:
            out[k] += float(t.get(k, 0.0))
    return out


def _stages(plan) -> list:
    """The timing of every solver stage of a plan's nodes."""
    return [st for node in plan.nodes for st in node["timing"].get("stages", {}).values()]


def count_graph_fallbacks(fn, *args, **kwargs) -> tuple:
    """``(fn(*args, **kwargs), n)``: n the :func:`~warp_sdf.planning.push.shoot_push` calls that fell back from
    their CUDA graph to eager steps during the call (their warnings are counted, every one of them; the caller's
    warning filters otherwise apply as they are, and what they let through is shown as usual), so that a benchmark
    that asked for graphs says whether it got them."""
    import warnings

    from warp_sdf.planning.push import GRAPH_FALLBACK

    with warnings.catch_warnings(record=True) as caught:
        warnings.filterwarnings("always", message=".*" + GRAPH_FALLBACK)
        out = fn(*args, **kwargs)
    n = 0
    for w in caught:
        n += GRAPH_FALLBACK in str(w.message)
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return out, n


def bench_plan(device: str = "cpu", scenes: int = 2, seed: int = 11, model: str | None = None,
               progress: bool = True, select: str = "violation", shoot: int = 0, jacobian: str = "auto",
               cuda_graph: bool = False, solver_graph: bool = False) -> dict:
    """Wall time to plan one push scene (every node's restarts), split into network, kernels, backward, the
    model rollout check, shooting (``select="rollout"``, ``shoot`` > 0) and the rest of the solver;
    ``jacobian``, ``cuda_graph``, ``solver_graph``: :attr:`~warp_sdf.planning.push.PushConfig.jacobian`,
    ``.cuda_graph`` (the shooting step), ``.solver_graph`` (the solver's inner step). With the solver's steps graphed
    (or fixed-shape), a step's evaluation, Jacobian and update are one launch sequence, timed whole as ``steps_s``
    (network, kernels and backward then hold only the first evaluation of each solve and the capture's Python)."""
    import torch

    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.pipeline import config_for
    from warp_sdf.planning.scenes import sample_push_scene
    from warp_sdf.planning.search import plan_push

    dyn = load_model(model, device)
    cfg = config_for(dyn, select=select, shoot_iterations=int(shoot), jacobian=jacobian, cuda_graph=cuda_graph,
                     solver_graph=solver_graph)
    rows = []
    for i in range(int(scenes)):
        kind = "box" if i % 2 == 0 else "l_shape"
        scene = sample_push_scene(seed, i, kind=kind)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        samples0 = getattr(dyn, "samples", 0)
        t0 = time.perf_counter()
        plan, fallbacks = count_graph_fallbacks(plan_push, scene, dyn, cfg, device=device)
        wall = time.perf_counter() - t0
        sp = _split(plan)
        other = max(0.0, wall - sp["learned_forward_s"] - sp["analytic_forward_s"] - sp["backward_s"]
                    - sp["step_s"] - sp["rollout_s"] - sp["shoot_s"])
        rows.append({"scene": i, "kind": kind, "wall_s": wall, "network_forward_s": sp["learned_forward_s"],
                     "kernels_forward_s": sp["analytic_forward_s"], "backward_s": sp["backward_s"],
                     "steps_s": sp["step_s"],
                     "solver_graph_replays": sum(int(st.get("graph_replays", 0)) for st in _stages(plan)),
                     "solver_graph_fallbacks": sum(st.get("graph_fallback") is not None for st in _stages(plan)),
                     "rollout_s": sp["rollout_s"], "shoot_s": sp["shoot_s"], "solver_other_s": other,
                     "network_samples": getattr(dyn, "samples", 0) - samples0,
                     "backward_passes": int(sp["backward_passes"]),
                     "problems": int(sum(n["restarts"] for n in plan.nodes)), "push_phases": len(plan.phases) // 2,
                     "graph_fallbacks": int(fallbacks), "verdict": plan.verdict,
                     # the plan itself, to compare planners (eager, graphed) on the same scenes
                     "violation": float(plan.violation), "model_coverage": float(plan.rollout_coverage)})
        if progress:
            fell = f", {fallbacks} shooting call(s) without their CUDA graph" if fallbacks else ""
            print(f"  {device} scene {i} ({kind}): {wall:.1f} s, {plan.verdict}{fell}", file=sys.stderr, flush=True)
    return {"device": device, "model": dyn.describe(), "select": select, "shoot": int(shoot), "jacobian": jacobian,
            # asked for; whether every shooting step got its graph: cuda_graph_fallbacks == 0 (and a CUDA device)
            "cuda_graph": bool(cuda_graph), "cuda_graph_fallbacks": int(sum(r["graph_fallbacks"] for r in rows)),
            "solver_graph": bool(solver_graph),
            "solver_graph_fallbacks": int(sum(r["solver_graph_fallbacks"] for r in rows)),
            "rows": rows,
            "median_wall_s": float(np.median([r["wall_s"] for r in rows]))}


def bench_plan_hang(device: str = "cpu", scenes: int = 2, seed: int = 11, model: str | None = None,
                    restarts: int = 20, progress: bool = True, starts: str = "auto") -> dict:
    """Wall time to plan one hang scene (``restarts`` problems in one batch), split like the push bench;
    ``starts``: the planner's starts (default the commands' ``auto``; ``HangPlanConfig.starts``)."""
    import torch

    from warp_sdf.planning import hang as ph

    m = ph.load_hang_model_for_planning(model, device)
    rows = []
    for i in range(int(scenes)):
        scene = ph.sample_hang_scene(seed, i)
        t0 = time.perf_counter()
        plan = ph.plan_hang(scene, m, ph.HangPlanConfig(restarts=int(restarts), starts=starts))
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
        t = plan.timing
        rows.append({"scene": i, "kind": "hang", "wall_s": wall, "network_forward_s": float(t.get("forward_s", 0.0)),
                     "kernels_forward_s": 0.0, "backward_s": float(t.get("backward_s", 0.0)), "rollout_s": 0.0, "shoot_s": 0.0,
                     "solver_other_s": max(0.0, wall - t.get("forward_s", 0.0) - t.get("backward_s", 0.0)),
                     "network_samples": int(plan.evaluations), "problems": int(restarts),
                     "verdict": f"{plan.verdict} ({int(plan.restart_found.sum())}/{restarts})"})
        if progress:
            print(f"  {device} hang scene {i}: {wall:.1f} s, {rows[-1]['verdict']}", file=sys.stderr, flush=True)
    return {"device": device, "task": "hang", "model": m.describe(), "starts": starts, "rows": rows,
            "median_wall_s": float(np.median([r["wall_s"] for r in rows]))}


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    parser.add_argument("--json", required=True, metavar="OUT")
    parser.add_argument("--device", default="cpu", help="comma-separated devices, or 'all' (cpu, and cuda if present)")
    parser.add_argument("--scenes", type=int, default=2, help="scenes per device (box, L-shape, ...)")
    parser.add_argument("--seed", type=int, default=11, help="the evaluation stream of the scenes")
    parser.add_argument("--model", default=None)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--task", default="push", choices=["push", "hang"],
                        help="push: one push scene (all its problems); hang: one hang scene (20 restarts); for hang "
                             "'network' is the whole forward evaluation (rendering, H_hang, H_coll)")
    parser.add_argument("--starts", default=None, choices=["auto", "uniform", "handle", "mixed"],
                        help="hang: the planner's starts (default auto, as plan hang)")
    from warp_sdf.planning.commands import add_jacobian_argument, add_plan_choice_arguments

    add_plan_choice_arguments(parser)
    add_jacobian_argument(parser)


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(int(args.threads))
    devices = args.device.split(",") if args.device != "all" else (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    from warp_sdf.planning.commands import cuda_graph_parts, plan_choice

    if args.task == "push":
        select, shoot = plan_choice(args)
        if args.starts is not None:
            raise UsageError("--starts places the hanging planner's starts: it goes with --task hang")
        shoot_graph, solver_graph = cuda_graph_parts(args)
        results = [bench_plan(d.strip(), args.scenes, args.seed, args.model, select=select, shoot=shoot,
                              jacobian=args.jacobian or "auto", cuda_graph=shoot_graph, solver_graph=solver_graph)
                   for d in devices]
    else:
        if args.select is not None or args.shoot is not None:
            raise UsageError("--select and --shoot choose among push plans: they go with --task push")
        if args.jacobian is not None or args.cuda_graph:
            raise UsageError("--jacobian and --cuda-graph are the push planner's: they go with --task push")
        results = [bench_plan_hang(d.strip(), args.scenes, args.seed, args.model, starts=args.starts or "auto")
                   for d in devices]
    from warp_sdf.sim.storage import json_safe, source_revision

    out = {"benchmark": f"plan {args.task}", "commit": source_revision(), "date": time.strftime("%Y-%m-%d"),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                       "torch_threads": torch.get_num_threads(),
                       "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None},
           "results": results}
    print(f"{'device':<7}{'scene':<14}{'wall s':>8}{'network':>9}{'kernels':>9}{'backward':>9}{'steps':>7}{'rollout':>9}{'shoot':>7}"
          f"{'solver':>8}{'samples':>9}  verdict")
    for r in results:
        for row in r["rows"]:
            print(f"{r['device']:<7}{str(row['scene']) + ' ' + row['kind']:<14}{row['wall_s']:>8.1f}"
                  f"{row['network_forward_s']:>9.1f}{row['kernels_forward_s']:>9.1f}{row['backward_s']:>9.1f}"
                  f"{row.get('steps_s', 0.0):>7.1f}"
                  f"{row['rollout_s']:>9.1f}{row['shoot_s']:>7.1f}{row['solver_other_s']:>8.1f}{row['network_samples']:>9}  {row['verdict']}")
    if args.task == "push":
        print("(seconds per scene: network = H_F forward incl. rendering; kernels = analytic terms; backward = the "
              "Jacobians' backward passes; steps = the solver's fixed-shape steps (CUDA graph replays with "
              "--cuda-graph solver|all: evaluation, Jacobian and update together); rollout = the model's open-loop "
              "check of the restarts; shoot = shooting through the model; solver = the rest)")
    else:
        print("(seconds per scene: network = the solver's forward evaluations (rendering, H_hang, H_coll); backward = "
              "the Jacobians' backward passes; solver = the rest: scoring the presampled and final poses, linear "
              "algebra)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(json_safe(out), indent=1, allow_nan=False))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0
