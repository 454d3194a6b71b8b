"""Which restart to execute: every phase-search node's best candidate, executed in Newton.

The pushing planner with ``--select rollout`` executes, when no restart is feasible, the restart whose
open-loop execution by the model covers the goal best, over all nodes of the phase search (ties by
violation; `warp_sdf.planning.search._pick`). At 50 + 50 Fig. 3 scenes its misses are mostly two-push plans
that the model itself put in the goal. This study replans scenes of an evaluation (the same planner, the
same settings, so the chosen plan is reproduced: checked against the evaluation's row), and executes in
Newton, beside the chosen plan, each node's best candidate by the same rule. A selection rule that differs
from today's only in which node it takes (e.g. "the one-push plan when its execution by the model covers
at least x") can then be scored exactly on every scene of the evaluation: scenes whose chosen plan is a
one-push plan keep it under such a rule, so only the two-push scenes need replanning.

    python scripts/push_selection_study.py --rows docs/fig3/rigidS2_box.json.scenes.jsonl --pushes 2 \
        --out study_box.jsonl --workers 2
    python scripts/push_selection_study.py --rows ... --out study_box.jsonl --analyse   # the rules' scores

Rows of `eval push-plan` from c53ded6 on keep every restart (``candidates``): ``--from-rows`` then executes
each node's best candidate from them, with no replanning (seconds a scene instead of minutes); the chosen
plan is then the evaluation's own, and ``rerun_gap`` says how far Newton moves when the same restart's path,
kept to 0.01 mm, is executed again.

One JSON line per scene (resumable: scenes already in OUT are skipped): the evaluation's coverage, the
replanned chosen plan's (node, restart, coverage in Newton, the model's coverage), and per node its best
candidate's push count, restart, the model's coverage, violation, coverage in Newton; and per node every
restart's model coverage, final pose of the model's execution, violation and other-terms violation,
for offline rules.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np


def _init(model: str, threads: int) -> None:
    from warp_sdf.planning._runner import init_worker

    init_worker(model, threads)


def _best(coverage, violation, other, slack: float):
    """Index of the node's best candidate by the rollout rule (None if none is within the slack)."""
    from warp_sdf.planning.search import rollout_eligible, rollout_key

    v = np.asarray(violation, dtype=np.float64)  # None (NaN in the planner) ranks last
    c = [(*rollout_key(coverage[b], v[b]), int(b))
         for b in rollout_eligible(np.asarray(coverage, dtype=np.float64), other, slack)]
    return None if not c else min(c)[2]


def _from_row(job):
    """A study row from an evaluation row that kept its candidates (no replanning): each node's best
    candidate executed in Newton; the chosen plan is the row's (its Newton coverage as evaluated)."""
    settings, r = job
    from warp_sdf.planning.evaluate import eval_scene, scene_config
    from warp_sdf.sim import check as sim_check

    scene = eval_scene(settings, r["index"])
    cfg = scene_config(settings, None)  # slack and dt as the evaluation had them (no model needed for those)
    row = {"index": int(r["index"]), "plan_seconds": r["plan_seconds"], "from_rows": True, "nodes": []}
    chosen_xy = np.asarray(r["pusher_xy"])
    chosen = None
    for k, n in enumerate(r["candidates"]):
        xy = np.asarray(n["pusher_xy"])
        gap = np.abs(xy - chosen_xy[None]).max(axis=(1, 2)) if xy.shape[1:] == chosen_xy.shape else None
        if gap is not None and gap.min() <= 2e-5 and chosen is None:
            b = int(gap.argmin())
            chosen = {"node": k, "pushes": n["pushes"], "restart": b, "model_coverage": n["rollout_coverage"][b],
                      "violation": n["violation"][b], "coverage": r["coverage"]}
        b = _best(n["rollout_coverage"], n["violation"], n.get("violation_other"), cfg.select_slack)
        best = None
        if b is not None:
            res = sim_check.check_push_plan(scene.check_dict(), xy[b], pusher_xy0=scene.pusher_xy0, dt=float(cfg.dt))
            best = {"restart": int(b), "model_coverage": n["rollout_coverage"][b], "violation": n["violation"][b],
                    "coverage": float(res.coverage)}
        row["nodes"].append({"pushes": n["pushes"], "feasible": bool(n.get("feasible", False)), "best": best,
                             "model_coverage": n["rollout_coverage"], "violation": n["violation"],
                             "model_final_pose": [[np.nan] * 3 if p is None else p for p in n["rollout_final_pose"]],
                             "violation_other": n.get("violation_other")})
    if chosen is None:
        return {"index": int(r["index"]), "error": "the row's plan is none of its candidates"}
    # the same path re-executed (paths are kept to 0.01 mm): how far Newton moves under that rounding
    same = row["nodes"][chosen["node"]]["best"]
    if same is not None and same["restart"] == chosen["restart"]:
        row["rerun_gap"] = abs(same["coverage"] - chosen["coverage"])
    row["chosen"] = chosen
    return row


def _one(job):
    settings, index = job
    from warp_sdf.planning.evaluate import _model, eval_scene, scene_config
    from warp_sdf.planning.push import solve_push_node
    from warp_sdf.planning.search import _pick, search_phases
    from warp_sdf.sim import check as sim_check

    dyn = _model()  # the worker's model (init_worker named it), on the CPU
    scene = eval_scene(settings, index)
    cfg = scene_config(settings, dyn)
    t0 = time.perf_counter()
    nodes = search_phases(lambda k: solve_push_node(scene, dyn, k, cfg, device="cpu"), cfg.max_push_phases)
    plan_s = time.perf_counter() - t0
    chosen_node, chosen_b = _pick(nodes, cfg.select, cfg.select_slack, cfg.prefer_fewer)

    def execute(node, b):
        r = sim_check.check_push_plan(scene.check_dict(), node.pusher_xy[b][1:], pusher_xy0=scene.pusher_xy0,
                                      dt=float(cfg.dt))
        return float(r.coverage)

    row = {"index": int(index), "plan_seconds": plan_s,
           "chosen": {"node": nodes.index(chosen_node), "pushes": len(chosen_node.phases) // 2,
                      "restart": int(chosen_b), "model_coverage": float(chosen_node.rollout_coverage[chosen_b]),
                      "violation": float(chosen_node.violation[chosen_b]),
                      "coverage": execute(chosen_node, chosen_b)},
           "nodes": []}
    for n in nodes:
        b = _best([float(v) for v in n.rollout_coverage], n.violation, n.violation_other, cfg.select_slack)
        best = None if b is None else {"restart": int(b), "model_coverage": float(n.rollout_coverage[b]),
                                       "violation": float(n.violation[b]), "coverage": execute(n, b)}
        row["nodes"].append({"pushes": len(n.phases) // 2, "feasible": bool(n.feasible), "best": best,
                             "model_coverage": [None if not np.isfinite(v) else float(v) for v in n.rollout_coverage],
                             "violation": [float(v) for v in n.violation],
                             "model_final_pose": np.asarray(n.rollout_pose)[:, -1].tolist(),
                             "violation_other": None if n.violation_other is None
                             else [float(v) for v in n.violation_other]})
    return row


def margin(scene, pose) -> float:
    """How deep the footprint at ``pose`` lies inside the (axis-aligned) goal square [m]: the least distance of
    a footprint vertex to the square's boundary (negative: a vertex is outside)."""
    v = scene.footprint_at(pose) - np.asarray(scene.goal.center)
    return float(scene.goal.half_extent - np.abs(v).max())


def analyse(study: Path, eval_rows: dict, settings: dict, sure: float = 0.95) -> None:
    """Score node-choice rules on the replanned scenes: mean and median Newton coverage, paired counts."""
    from warp_sdf.planning.evaluate import eval_scene

    rows = [json.loads(l) for l in study.read_text().splitlines() if l.strip()]
    rules = {"chosen (today's rule)": [], f"one push when the model's execution covers >= {sure:.2f}": [],
             "the node best whose model execution ends deepest in the goal": [], "best node in Newton (oracle)": []}
    for r in rows:
        scene = eval_scene(settings, r["index"])
        best = {n["pushes"]: n["best"] for n in r["nodes"] if n["best"] is not None}
        chosen = r["chosen"]["coverage"]
        rules["chosen (today's rule)"].append(chosen)
        one = best.get(1)
        feasible = any(n["feasible"] for n in r["nodes"])  # then every rule takes the feasible plan (search._pick)
        rules[f"one push when the model's execution covers >= {sure:.2f}"].append(
            one["coverage"] if one is not None and one["model_coverage"] >= sure and not feasible else chosen)
        deep = []
        for n in r["nodes"]:
            if n["best"] is not None:
                pose = n["model_final_pose"][n["best"]["restart"]]
                deep.append((margin(scene, pose) if np.all(np.isfinite(pose)) else -np.inf, n["best"]["coverage"]))
        rules["the node best whose model execution ends deepest in the goal"].append(
            max(deep)[1] if deep and not feasible else chosen)
        rules["best node in Newton (oracle)"].append(max([b["coverage"] for b in best.values()] + [chosen]))
    gaps = [r["rerun_gap"] for r in rows if "rerun_gap" in r]
    if gaps:
        print(f"the chosen restart's path re-executed (kept to 0.01 mm): Newton coverage moves by median "
              f"{100 * np.median(gaps):.2f}, at most {100 * max(gaps):.2f} points ({len(gaps)} scenes)")
    base = np.array(rules["chosen (today's rule)"])
    print(f"{sum(any(n['feasible'] for n in r['nodes']) for r in rows)} of them with a feasible node (kept by every rule)")
    print(f"{len(rows)} scenes; eval rows' coverage (the original run) median "
          f"{100 * np.median([eval_rows[r['index']]['coverage'] for r in rows]):.1f} %, "
          f"{'the rows' if rows and rows[0].get('from_rows') else 'replanned'} chosen median "
          f"{100 * np.median(base):.1f} %")
    print_rules(rules, base)


def print_rules(rules: dict, base: np.ndarray) -> None:
    """The rules' Newton coverages as a markdown table, paired against ``base`` (today's choice)."""
    print("| rule | median | mean | >= 95 % | better / worse than today's |\n|---|---:|---:|---:|---:|")
    for name, c in rules.items():
        c = np.array(c)
        print(f"| {name} | {100 * np.median(c):.1f} % | {100 * c.mean():.1f} % | {int((c >= 0.95).sum())} | "
              f"{int((c > base + 1e-3).sum())} / {int((c < base - 1e-3).sum())} |")


def read_rows(path) -> dict:
    """An evaluation's ``OUT.scenes.jsonl``: scene index -> row."""
    rows = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            rows[r["index"]] = r
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", required=True, help="an eval push-plan OUT.scenes.jsonl (its settings are replanned)")
    ap.add_argument("--pushes", type=int, default=None, help="only scenes whose chosen plan had this many pushes")
    ap.add_argument("--indices", default=None, help="only these scene indices (comma-separated)")
    ap.add_argument("--model", default=None, help="the model to load (default: the rows' settings)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--analyse", action="store_true", help="score node-choice rules on OUT (no planning)")
    ap.add_argument("--from-rows", action="store_true",
                    help="no replanning: the candidates the evaluation's rows kept (eval push-plan since c53ded6)")
    ap.add_argument("--sure", type=float, default=0.95, help="the one-push rule's threshold on the model's coverage")
    args = ap.parse_args(argv)
    rows = read_rows(args.rows)
    settings = dict(next(iter(rows.values()))["settings"])
    if args.model:
        settings["model"] = args.model
    todo = sorted(i for i, r in rows.items() if args.pushes is None or r.get("push_phases") == args.pushes)
    if args.indices:
        keep = {int(t) for t in args.indices.split(",")}
        todo = [i for i in todo if i in keep]
    out = Path(args.out)
    if args.analyse:
        analyse(out, rows, settings, args.sure)
        return 0
    done = set()
    if out.exists():
        done = {json.loads(l)["index"] for l in out.read_text().splitlines() if l.strip()}
    todo = [i for i in todo if i not in done]
    if args.from_rows:
        failed = [i for i in todo if "error" in rows[i]]
        if failed:
            print(f"{len(failed)} scene(s) ended in an error in the evaluation (e.g. {failed[0]}): skipped", file=sys.stderr)
            todo = [i for i in todo if i not in failed]
        if settings.get("select") != "rollout":
            print("error: --from-rows scores the rollout choice's candidates; these rows are "
                  f"select={settings.get('select', 'violation')!r} (only feasible restarts were executed by the model)",
                  file=sys.stderr)
            return 2
        missing = [i for i in todo if "candidates" not in rows[i]]
        if missing:
            print(f"error: {len(missing)} row(s) kept no candidates (e.g. scene {missing[0]}): replan without "
                  "--from-rows", file=sys.stderr)
            return 2
    print(f"{len(todo)} scene(s) to {'execute' if args.from_rows else 'replan'} ({len(done)} in {out})", file=sys.stderr)
    fn, jobs = (_from_row, [(settings, rows[i]) for i in todo]) if args.from_rows else (_one, [(settings, i) for i in todo])
    init = (None, ()) if args.from_rows else (_init, (settings["model"], 1))
    import contextlib

    with contextlib.ExitStack() as stack:
        if args.workers == 1:  # in this process (also when the script is loaded by path, as the tests do)
            if init[0] is not None:
                import signal

                init[0](*init[1])
                signal.signal(signal.SIGINT, signal.default_int_handler)
            results = map(fn, jobs)
        else:
            pool = stack.enter_context(mp.get_context("spawn").Pool(args.workers, initializer=init[0],
                                                                    initargs=init[1]))
            results = pool.imap_unordered(fn, jobs)
        for row in results:
            if "error" in row:
                print(f"scene {row['index']}: {row['error']}: skipped", file=sys.stderr)
                continue
            row["eval_coverage"] = rows[row["index"]]["coverage"]
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            c = row["chosen"]
            alts = " ".join(f"{n['pushes']}p:{'-' if n['best'] is None else '%.2f/%.2f' % (n['best']['model_coverage'], n['best']['coverage'])}"
                            for n in row["nodes"])
            print(f"scene {row['index']}: eval {row['eval_coverage']:.3f} chosen {c['pushes']}p {c['coverage']:.3f} | "
                  f"best per node (model/Newton) {alts} | {row['plan_seconds']:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
