"""The default planner end to end on the CPU with its solves in fixed-shape mode (the steps ``--cuda-graph`` captures
and replays on a card: a batch per outer iteration, masked updates) against the gathered solver, on the same scenes:
verdict, violation, model coverage, push phases, network samples and the largest difference of the pusher paths.

2026-12-25 (97a6d0f's solver, scenes 2 and 3 of seed 11, this 2-core VM): the box the one-push node solves gives the same plan to
the last digit (path difference 0.0, 4,624 samples both); the hard L-shape (infeasible either way, model coverage
1.0 both) ends with another plan (one push, violation 16.5, against two pushes, 18.6; 28,816 / 29,152 samples):
float rounding grows over the ~100 Levenberg-Marquardt steps of an infeasible problem (a row's Jacobian varies at
1e-16 with the batch it is in), so a hard scene's plan depends on it.

Usage: python3 tools/perf/fixed_shape_ab.py [--seed S] [--scenes I:KIND ...] [--threads N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--scenes", nargs="+", default=["2:box", "3:l_shape"], metavar="I:KIND")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from warp_sdf.planning import problem as P
    from warp_sdf.planning import solver as S
    from warp_sdf.planning.commands import DEFAULT_SELECT, DEFAULT_SHOOT, load_model
    from warp_sdf.planning.pipeline import config_for
    from warp_sdf.planning.scenes import sample_push_scene
    from warp_sdf.planning.search import plan_push

    torch.set_num_threads(args.threads)
    dyn = load_model(None, "cpu")
    cfg = config_for(dyn, select=DEFAULT_SELECT, shoot_iterations=DEFAULT_SHOOT if DEFAULT_SELECT == "rollout" else 0)
    scenes = [(int(s.split(":")[0]), s.split(":")[1]) for s in args.scenes]
    gathered_solve = S.solve
    out = {}
    try:
        for mode in ("gathered", "fixed"):
            def solve(*a, _fixed=(mode == "fixed"), **k):
                return gathered_solve(*a, **({**k, "fixed_shape": True} if _fixed else k))

            P.solve = solve  # what TrajectoryProblem.solve calls
            out[mode] = []
            for index, kind in scenes:
                scene = sample_push_scene(args.seed, index, kind=kind)
                s0, t0 = dyn.samples, time.perf_counter()
                plan = plan_push(scene, dyn, cfg, device="cpu")
                out[mode].append({"scene": index, "kind": kind, "seconds": time.perf_counter() - t0,
                                  "verdict": plan.verdict, "violation": float(plan.violation),
                                  "model_coverage": float(plan.rollout_coverage), "push_phases": len(plan.phases) // 2,
                                  "samples": dyn.samples - s0, "pusher_xy": np.asarray(plan.pusher_xy).tolist()})
    finally:
        P.solve = gathered_solve
    print(f"{'scene':<12}{'mode':<10}{'verdict':<12}{'violation':>10}{'coverage':>10}{'pushes':>7}{'samples':>9}{'s':>7}")
    for a, b in zip(out["gathered"], out["fixed"]):
        for mode, r in (("gathered", a), ("fixed", b)):
            print(f"{str(r['scene']) + ' ' + r['kind']:<12}{mode:<10}{r['verdict']:<12}{r['violation']:>10.3f}"
                  f"{r['model_coverage']:>10.3f}{r['push_phases']:>7}{r['samples']:>9}{r['seconds']:>7.1f}")
        pa, pb = np.asarray(a["pusher_xy"]), np.asarray(b["pusher_xy"])
        diff = float(np.abs(pa - pb).max()) if pa.shape == pb.shape else float("nan")
        a["path_difference_m"] = diff
        print(f"  largest pusher path difference: {diff:.3g} m" + ("" if pa.shape == pb.shape else " (other push count)"))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seed": args.seed, "rows": out}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
