"""Count the host steps of planning one push scene: dispatched aten ops (a TorchDispatchMode, so the backward
passes' ops count too) and Warp launches, per stage of the planner. On a GPU each op costs the host a few
microseconds whatever its size (`host_probe.py`: a small torch add 7.4 us, a Warp launch 17.4 us on an H100), so
the counts, taken on the CPU, bound what an eager planner step can cost there and say which stage to fold into
fewer ops or a CUDA graph.

Usage: python3 tools/perf/plan_op_count.py [--model NAME] [--select rollout|violation] [--shoot N]
                                           [--seed S] [--index I] [--kind box|l_shape] [--jacobian MODE]
                                           [--json OUT]

Stages: ``shoot`` (push.shoot_push: on CUDA its step is one graph replay), ``rollout`` (push.rollout_push, the
model's open-loop checks), ``evaluate`` (TrajectoryProblem.evaluate_expanded: the trial evaluations),
``jacobian`` (jacobian_expanded: the one-pass Jacobian, CUDA's default mode), ``solve`` (the rest of
TrajectoryProblem.solve: the solver's bookkeeping and, with the per-group Jacobian, the CPU's default, its
backward passes), ``other``. Counting slows the run (a Python call per op).
Launches are counted at warp_sdf._warp.launch, the one place every Warp kernel of the package is launched from.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time


def main(argv=None) -> int:
    from _planscene import Stages, add_scene_arguments, select_and_shoot

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, threads=2)
    ap.add_argument("--jacobian", default="auto", choices=["auto", "groups", "replicated"],
                    help="the solver's Jacobian mode (auto: per-group on the CPU; replicated is CUDA's default)")
    args = ap.parse_args(argv)

    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    from warp_sdf import _warp
    from warp_sdf.planning import pipeline, problem, push, search
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.scenes import sample_push_scene

    torch.set_num_threads(args.threads)
    select, shoot = select_and_shoot(args)
    stage = Stages()
    ops, launches, names = collections.Counter(), collections.Counter(), collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, a=(), kw=None):
            ops[stage.now] += 1
            names[(stage.now, str(func.overloadpacket))] += 1
            return func(*a, **(kw or {}))

    push.shoot_push = stage.wrap("shoot", push.shoot_push)
    push.rollout_push = stage.wrap("rollout", push.rollout_push)
    problem.TrajectoryProblem.solve = stage.wrap("solve", problem.TrajectoryProblem.solve)
    problem.TrajectoryProblem.evaluate_expanded = stage.wrap("evaluate", problem.TrajectoryProblem.evaluate_expanded)
    problem.TrajectoryProblem.jacobian_expanded = stage.wrap("jacobian", problem.TrajectoryProblem.jacobian_expanded)
    launch = _warp.launch

    def counted_launch(*a, **k):
        launches[stage.now] += 1
        return launch(*a, **k)

    _warp.launch = counted_launch
    dyn = load_model(args.model)
    cfg = pipeline.config_for(dyn, select=select, shoot_iterations=shoot, jacobian=args.jacobian)
    scene = sample_push_scene(args.seed, args.index, kind=args.kind)
    t0 = time.perf_counter()
    with Count():
        plan = search.plan_push(scene, dyn, cfg, device="cpu")
    wall = time.perf_counter() - t0
    rows = [{"stage": s, "aten_ops": ops[s], "warp_launches": launches[s],
             "top_ops": [[n, c] for (st, n), c in names.most_common() if st == s][:8]}
            for s in sorted(set(ops) | set(launches), key=lambda s: -ops[s])]
    print(f"plan push, scene {args.kind} {args.seed}/{args.index}, {dyn.describe()}, select {select}, shoot {shoot}, "
          f"Jacobian {args.jacobian}: "
          f"{wall:.0f} s counted, {plan.verdict}, {len(plan.phases) // 2} push(es), {dyn.samples} network samples")
    print(f"| stage | aten ops | Warp launches | most frequent ops |\n|---|---:|---:|---|")
    for r in rows:
        top = ", ".join(f"{n.replace('aten.', '')} {c}" for n, c in r["top_ops"][:5])
        print(f"| {r['stage']} | {r['aten_ops']:,} | {r['warp_launches']:,} | {top} |")
    total_ops, total_launches = sum(ops.values()), sum(launches.values())
    print(f"| total | {total_ops:,} | {total_launches:,} | |")
    if args.json:
        from warp_sdf.sim.storage import source_revision

        out = {"scene": {"seed": args.seed, "index": args.index, "kind": args.kind}, "model": dyn.describe(),
               "select": select, "shoot": shoot, "jacobian": args.jacobian, "verdict": plan.verdict,
               "network_samples": int(dyn.samples),
               "counted_wall_s": wall, "stages": rows, "aten_ops": total_ops, "warp_launches": total_launches,
               "commit": source_revision(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
