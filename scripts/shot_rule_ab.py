"""The shot-path rule, A/B on the same scenes: replan an evaluation's scenes with the rule before 2026-12-24.

Since 2026-12-24 a restart that is a solution of problem (2) (feasible, the model's execution in the goal) keeps its
seed where the shot path's plan is not a solution (``planning.push.shot_lost_solution``; the settings say
``shoot_keeps_solutions``). Before, the shot path replaced it on any rise of the model's coverage. This replans the
scenes ``--scenes`` of the rows ``--rows`` (an ``eval push-plan`` file of the new rule) with the old one
(``PushConfig.shoot_keeps_solutions=False``: the rows' settings without the key, as ``evaluate.scene_config``
reads them), the same code, model and scenes, and prints both rows side by side:

    python scripts/shot_rule_ab.py --rows s51k_l_shape.json.scenes.jsonl --out s51old_l.jsonl --scenes 6,12,16

One JSON line per scene (an ``eval push-plan`` row, its settings without the key; resumable: scenes already in
--out are skipped).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", required=True, help="eval push-plan rows (OUT.scenes.jsonl) of the current rule")
    ap.add_argument("--out", required=True, help="JSONL of the replanned rows (appended; resumable)")
    ap.add_argument("--scenes", required=True, help="comma-separated scene indices")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    from warp_sdf.planning import evaluate as E
    from warp_sdf.planning._runner import read_rows

    settings, rows = E.finished_rows(args.rows)
    if settings is None or not settings.get("shoot") or not settings.get("shoot_keeps_solutions"):
        print(f"{args.rows}: not rows of the current shooting rule (settings {settings})", file=sys.stderr)
        return 2
    try:
        wanted = [int(i) for i in args.scenes.split(",") if i.strip()]
    except ValueError:
        print(f"--scenes: comma-separated integers, got {args.scenes!r}", file=sys.stderr)
        return 2
    missing = [i for i in wanted if i not in rows]
    if missing:
        print(f"{args.rows} has no finished row of scene(s) {missing}", file=sys.stderr)
        return 2
    old = {k: v for k, v in settings.items() if k != "shoot_keeps_solutions"}
    out = Path(args.out)
    done = {r["index"] for _, r in read_rows(out)} if out.exists() else set()  # a line cut by an interruption runs again
    torch.set_num_threads(int(args.threads))
    E.WORKER["model_name"] = "plan" if old["model"] == "default" else old["model"]

    def show(i, r):
        n = rows[i]
        print(f"scene {i}: rule before {r['verdict']}, {r['push_phases']} push(es), {100 * r['coverage']:.1f} %"
              f" | current {n['verdict']}, {n['push_phases']} push(es), {100 * n['coverage']:.1f} %", flush=True)

    for i in wanted:
        if i in done:
            continue
        r = E._solve_scene((old, i))
        r["settings"] = old
        with out.open("a") as f:
            f.write(json.dumps(r) + "\n")
        show(i, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
