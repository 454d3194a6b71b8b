"""What one fixed-shape solver step (the step a CUDA graph captures with ``--cuda-graph``) launches, counted on the
CPU: the aten ops (forward and backward; the metadata-only ones, view, detach, slice, ..., launch no kernel) and the
Warp launches, for the one-push and two-push main problems of one push scene. On a card a replay pays a few
microseconds per kernel plus the kernels' own work, so this is the floor of a replay where the work is small.

2026-12-25, the default model, scene 1 of seed 11 (L-shape): 1,853 aten ops and 72 Warp launches a step for both
nodes (B 4, N 16 and B 16, N 32): every op is batched over restarts and steps, so the count does not grow with them.

Usage: python3 tools/perf/step_op_count.py [--model NAME] [--seed S] [--index I] [--kind box|l_shape] [--json OUT]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys


def main(argv=None) -> int:
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from _planscene import add_scene_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, threads=2)
    args = ap.parse_args(argv)

    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    from warp_sdf import _warp
    from warp_sdf.planning import solver as S
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.pipeline import config_for
    from warp_sdf.planning.push import build_push_problem
    from warp_sdf.planning.scenes import sample_push_scene

    torch.set_num_threads(args.threads)
    dyn = load_model(args.model, "cpu")
    cfg = config_for(dyn)
    scene = sample_push_scene(args.seed, args.index, kind=args.kind)
    launches = [0]
    launch = _warp.launch

    def counted_launch(*a, **k):
        launches[0] += 1
        return launch(*a, **k)

    class Ops(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.n = collections.Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.n[str(func).split(".")[1]] += 1
            return func(*args, **(kwargs or {}))

    rows = []
    _warp.launch = counted_launch
    try:
        for pushes in (1, 2):
            spec = build_push_problem(scene, dyn, pushes, cfg, device="cpu")
            problem, x = spec.problem, spec.x0.double()
            seen = []

            class CountedStep:  # stands in for the CUDA graph: runs the fixed-shape step eagerly, counted once
                def __init__(self, step, state, inputs=()):
                    self.step, self.replays, self.failed = step, 0, None

                def __call__(self):
                    if seen:
                        self.step()
                        return False
                    before, ops = launches[0], Ops()
                    with ops:
                        self.step()
                    seen.append((ops.n, launches[0] - before))
                    return False

                def close(self):
                    pass

            graph = S._StepGraph
            S._StepGraph = CountedStep
            try:
                S.solve(lambda xe, i: problem.evaluate_expanded(xe, i), x,
                        dataclasses.replace(cfg.solver, outer_iterations=1, inner_iterations=1),
                        x_scale=problem.x_scale(), structure=problem.structure(),
                        expansion=problem.expansion() if problem._held else None,
                        jacobian=problem.jacobian_expanded, cuda_graph=True)
            finally:
                S._StepGraph = graph
            ops, warp = seen[0]
            rows.append({"push_phases": pushes, "restarts": problem.batch, "steps": problem.step_count,
                         "aten_ops": sum(ops.values()), "warp_launches": warp, "most_common": ops.most_common(12)})
    finally:
        _warp.launch = launch
    print(f"{'pushes':>6}{'B':>4}{'N':>4}{'aten ops':>10}{'Warp':>6}  most common")
    for r in rows:
        print(f"{r['push_phases']:>6}{r['restarts']:>4}{r['steps']:>4}{r['aten_ops']:>10}{r['warp_launches']:>6}  "
              + ", ".join(f"{k} {v}" for k, v in r["most_common"][:6]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"model": dyn.describe(), "seed": args.seed, "index": args.index, "kind": args.kind, "rows": rows},
                      f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
