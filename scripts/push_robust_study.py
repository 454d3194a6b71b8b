"""Does a plan that the model executes robustly also work in Newton? A study of the rollout choice.

The default pushing planner (``--select rollout``) executes the restart whose open-loop execution by the
model covers the goal best. Its misses are mostly plans the model itself put in the goal (docs/results.md,
Fig. 3): the model is wrong about Newton there. A second guess (``--second-model M``): plans that another
trained model does not also put in the goal; each candidate is executed by M too (unperturbed), and rules that
rank by the two models' worst or mean coverage are scored. One guess at which of them: plans that work in the model only
on a knife's edge (a contact near a corner, a grazing push), so that a small change of the pusher path
changes the outcome. This study takes an evaluation's rows (``eval push-plan`` keeps every restart since
c53ded6), and for each scene's candidates that the model expects to do well (model coverage >= --min-model,
other terms within the choice's slack) executes, in the model, the candidate's pusher path perturbed
--samples times (a global offset and per-step noise, both --sigma), and once in Newton unperturbed. Rules
that rank by the perturbed coverage can then be scored against today's choice without replanning.

    python scripts/push_robust_study.py --rows def_box.json.scenes.jsonl --out robust_box.jsonl
    python scripts/push_robust_study.py --rows def_box.json.scenes.jsonl --out robust_box.jsonl --analyse
    python scripts/push_robust_study.py --rows s51p_box.json.scenes.jsonl --out ens_box.jsonl --samples 0 \
        --second-model rigid

One JSON line per scene (resumable): per evaluated candidate its node's push count, restart, violation, the
model's coverage, the perturbed coverages and the Newton coverage; the chosen plan's Newton coverage is the
evaluation's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from push_selection_study import print_rules, read_rows  # the sibling study (this script's folder is on sys.path)


def _scene_row(settings: dict, r: dict, dyn, samples: int, sigma: float, min_model: float, seed: int,
               dyn2=None) -> dict:
    import torch

    from warp_sdf.planning.evaluate import eval_scene, scene_config
    from warp_sdf.planning.push import build_push_problem, execute_in_model, rollout_push
    from warp_sdf.planning.search import rollout_eligible
    from warp_sdf.sim import check as sim_check

    scene = eval_scene(settings, r["index"])
    cfg = scene_config(settings, dyn)
    rng = np.random.default_rng(seed + int(r["index"]))
    chosen_xy = np.asarray(r["pusher_xy"])
    out = {"index": int(r["index"]), "coverage": r["coverage"], "candidates": []}
    t0 = time.perf_counter()
    for n in r["candidates"]:
        cov = np.asarray(n["rollout_coverage"], dtype=np.float64)  # None (not executed): NaN
        rows = [int(b) for b in rollout_eligible(cov, n.get("violation_other"), cfg.select_slack) if cov[b] >= min_model]
        if not rows:
            continue
        spec = build_push_problem(scene, dyn, n["pushes"], cfg)
        xy = np.asarray(n["pusher_xy"])[rows]  # (k, N, 2)
        k, steps = xy.shape[:2]
        start = np.broadcast_to(np.asarray(scene.pusher_xy0, dtype=np.float64), (k, 1, 2))
        base = np.concatenate([start, xy], axis=1)  # (k, N + 1, 2), row 0 the observed start
        noise = (rng.normal(0.0, sigma, (k, samples, 1, 2)) + rng.normal(0.0, sigma, (k, samples, steps, 2)))
        pert = np.repeat(base[:, None], samples, axis=1).copy()
        pert[:, :, 1:] += noise
        paths = np.concatenate([base[:, None], pert], axis=1).reshape(k * (samples + 1), steps + 1, 2)
        poses = torch.zeros(paths.shape[0], steps + 1, 3, dtype=torch.float64)
        poses[..., :2] = torch.from_numpy(paths)
        qo, _ = rollout_push(spec.problem, dyn, poses)
        qo = qo.double().cpu().numpy().reshape(k, samples + 1, steps + 1, 3)
        second = [None] * k
        if dyn2 is not None:
            second = execute_in_model(spec.problem, dyn2, scene, poses.reshape(k, samples + 1, steps + 1, 3)[:, 0])[1]
            second = [float(v) for v in second]
        for j, b in enumerate(rows):
            model = [float(scene.coverage(qo[j, s, -1])) for s in range(samples + 1)]
            res = sim_check.check_push_plan(scene.check_dict(), xy[j], pusher_xy0=scene.pusher_xy0, dt=float(cfg.dt))
            out["candidates"].append({
                "pushes": n["pushes"], "restart": int(b), "violation": n["violation"][b], "model_coverage": float(cov[b]),
                "model_again": model[0], "perturbed": model[1:], "newton": float(res.coverage),
                **({"second": second[j]} if dyn2 is not None else {}),
                "chosen": bool(xy[j].shape == chosen_xy.shape and np.abs(xy[j] - chosen_xy).max() <= 2e-5)})
    out["seconds"] = time.perf_counter() - t0
    return out


def analyse(path: Path) -> None:
    from warp_sdf.planning.search import rollout_key

    rows = [json.loads(l) for l in path.read_text().splitlines() if l.strip()]
    perturbed = any(e["perturbed"] for r in rows for e in r["candidates"])
    two = any("second" in e for r in rows for e in r["candidates"])
    names = ["chosen (today's rule)"]
    if perturbed:
        names += ["best mean coverage under perturbation", "best 25th percentile under perturbation",
                  "best worst case under perturbation", "fewest pushes among model >= 0.99, then mean"]
    if two:
        names += ["best worst case of the two models", "best mean of the two models", "best by the second model alone"]
    names.append("best in Newton among these (oracle)")
    rules = {k: [] for k in names}
    skipped = 0
    for r in rows:
        c = r["candidates"]
        # today's choice executed here where it is among the candidates (a row planned on another machine may
        # have been checked by a Newton that differs: scripts/recheck_newton.py), else the row's own check
        chosen = [e["newton"] for e in c if e.get("chosen")]
        base = chosen[0] if chosen else r["coverage"]
        rules["chosen (today's rule)"].append(base)
        if not c:
            skipped += 1
            for k in list(rules)[1:]:
                rules[k].append(base)
            continue

        def pick(score):
            return max(c, key=lambda e: (score(e), tuple(-v for v in rollout_key(e["model_coverage"], e["violation"]))))

        if perturbed:
            rules["best mean coverage under perturbation"].append(
                pick(lambda e: round(float(np.mean(e["perturbed"])), 6))["newton"])
            rules["best 25th percentile under perturbation"].append(
                pick(lambda e: round(float(np.percentile(e["perturbed"], 25)), 6))["newton"])
            rules["best worst case under perturbation"].append(
                pick(lambda e: round(float(np.min(e["perturbed"])), 6))["newton"])
            sure = [e for e in c if e["model_coverage"] >= 0.99]
            fewest = min(e["pushes"] for e in sure) if sure else None
            rules["fewest pushes among model >= 0.99, then mean"].append(
                max([e for e in sure if e["pushes"] == fewest], key=lambda e: np.mean(e["perturbed"]))["newton"]
                if sure else r["coverage"])
        if two:
            rules["best worst case of the two models"].append(
                pick(lambda e: round(min(e["model_coverage"], e["second"]), 6))["newton"])
            rules["best mean of the two models"].append(
                pick(lambda e: round(0.5 * (e["model_coverage"] + e["second"]), 6))["newton"])
            rules["best by the second model alone"].append(pick(lambda e: round(e["second"], 6))["newton"])
        rules["best in Newton among these (oracle)"].append(max(e["newton"] for e in c))
    # how well each score predicts the Newton outcome among the candidates of a scene
    from itertools import combinations

    scores = [("model coverage", lambda e: e["model_coverage"])]
    if perturbed:
        scores.append(("mean perturbed", lambda e: np.mean(e["perturbed"])))
    if two:
        scores += [("the second model", lambda e: e["second"]),
                   ("the two models' worst", lambda e: min(e["model_coverage"], e["second"]))]
    agree = {name: [0, 0] for name, _ in scores}
    for r in rows:
        for a, b in combinations(r["candidates"], 2):
            if abs(a["newton"] - b["newton"]) < 0.05:
                continue
            better = a["newton"] > b["newton"]
            for name, s in scores:
                if abs(s(a) - s(b)) > 1e-6:
                    agree[name][0] += int((s(a) > s(b)) == better)
                    agree[name][1] += 1
    n_c = [len(r["candidates"]) for r in rows]
    print(f"{len(rows)} scenes, {sum(n_c)} candidates (median {np.median(n_c):.0f} a scene; {skipped} scenes with none)")
    for name, (ok, tot) in agree.items():
        print(f"pairs of candidates >= 5 points apart in Newton ordered right by {name}: {ok} of {tot}")
    print_rules(rules, np.array(rules["chosen (today's rule)"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", required=True, help="an eval push-plan OUT.scenes.jsonl that kept its candidates")
    ap.add_argument("--out", required=True)
    ap.add_argument("--samples", type=int, default=8, help="perturbed executions per candidate (0: none)")
    ap.add_argument("--second-model", default=None, metavar="M",
                    help="also execute each candidate with this model (a shipped name or checkpoint)")
    ap.add_argument("--sigma", type=float, default=0.0015, help="perturbation scale [m] (offset and per step)")
    ap.add_argument("--min-model", type=float, default=0.9, help="candidates whose model coverage reaches this")
    ap.add_argument("--indices", default=None, help="only these scene indices (comma-separated)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--analyse", action="store_true", help="score the rules on OUT (nothing executed)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.analyse:
        analyse(out)
        return 0
    rows = read_rows(args.rows)
    settings = dict(next(iter(rows.values()))["settings"])
    if settings.get("select") != "rollout":
        print("error: the rows are not of the rollout choice", file=sys.stderr)
        return 2
    todo = sorted(i for i, r in rows.items() if "candidates" in r and "error" not in r)
    if args.indices:
        keep = {int(t) for t in args.indices.split(",")}
        todo = [i for i in todo if i in keep]
    done = {json.loads(l)["index"] for l in out.read_text().splitlines() if l.strip()} if out.exists() else set()
    todo = [i for i in todo if i not in done]
    print(f"{len(todo)} scene(s) to study ({len(done)} in {out})", file=sys.stderr)
    import torch

    from warp_sdf.planning.commands import load_model
    from warp_sdf._quiet import init_warp

    init_warp()
    torch.set_num_threads(args.threads)
    dyn = load_model(settings["model"])
    dyn2 = load_model(args.second_model) if args.second_model else None
    for i in todo:
        row = _scene_row(settings, rows[i], dyn, args.samples, args.sigma, args.min_model, args.seed, dyn2)
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        c = row["candidates"]
        print(f"scene {i}: eval {row['coverage']:.3f}; {len(c)} candidates: "
              + " ".join(f"{e['pushes']}p m{e['model_coverage']:.2f}"
                         + (f"/p{np.mean(e['perturbed']):.2f}" if e["perturbed"] else "")
                         + (f"/s{e['second']:.2f}" if "second" in e else "") + f"/N{e['newton']:.2f}"
                         + ("*" if e["chosen"] else "") for e in c) + f" | {row['seconds']:.0f} s",
              file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
