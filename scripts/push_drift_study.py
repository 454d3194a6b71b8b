"""Where does a pushing plan's miss come from: the planner's drift within H_F, or the model?

A plan's object path is a decision variable: H_F only asks it to stay within a tolerance of the model's
prediction at every step, so the planned final pose can drift from where the model itself would move the object
(the slack adds up over the steps). For each finished scene of an evaluation this study executes the chosen pusher
path open loop in the model (``planning.push.rollout_push``, each prediction fitted by a rigid pose, as the
rollout choice does) and splits the planned pose's error against Newton's final pose into

* drift: the planned final pose against the model's own execution of the same pusher path;
* model: the model's execution against Newton's (the row's simulated final pose);

with the goal coverage of each of the three final poses. No replanning, no simulation: it reads the rows
(``eval push-plan`` keeps the chosen pusher path and both final poses) and runs one model execution per scene.

``--rechoose``: also the rollout choice (``--select rollout`` without shooting) made among the same solved
restarts (a row keeps every one: ``candidates``): each is executed in the model, the choice is
``search._pick``'s (a feasible restart by cost first; else the best model coverage among those whose other terms
are within the slack, ties by violation), and the chosen pusher path is executed in Newton. What the paper's
planner's restarts give under the other rule, without replanning; for rows of the paper's rule only (rows of
the rollout choice were chosen, and shot, already). The paths are the rows' (rounded to 0.01 mm) executed on this
machine, so a near-tie of two restarts' model coverages may fall the other way than on the machine of the rows.

    python scripts/push_drift_study.py --rows docs/fig3/h100/flow140_box.json.scenes.jsonl --out drift_flow_box.jsonl
    python scripts/push_drift_study.py --out drift_flow_box.jsonl --analyse

One JSON line per scene (resumable: scenes already in --out are skipped).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def pose_error(a, b) -> tuple:
    """(position [mm], |angle| [rad]) between two SE(2) poses (x, y, theta)."""
    d = (float(a[2]) - float(b[2]) + math.pi) % (2 * math.pi) - math.pi
    return 1000.0 * math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1])), abs(d)


def _pusher_poses(scene, xy: np.ndarray):
    """``(k, N + 1, 3)`` world pusher poses of pusher paths ``xy (k, N, 2)`` (the observed start prepended)."""
    import torch

    start = np.broadcast_to(np.asarray(scene.pusher_xy0, dtype=np.float64), (xy.shape[0], 1, 2))
    path = np.concatenate([start, xy], axis=1)
    poses = torch.zeros(path.shape[0], path.shape[1], 3, dtype=torch.float64)
    poses[..., :2] = torch.from_numpy(path)
    return poses


def rechoose(r: dict, dyn, scene, cfg) -> dict:
    """The rollout choice among the row's solved restarts, executed in Newton (see the module docstring)."""
    from warp_sdf.planning.push import build_push_problem, execute_in_model
    from warp_sdf.planning.search import rollout_eligible, rollout_key
    from warp_sdf.sim import check as sim_check

    if any(c["feasible"] for c in r["candidates"]):  # a feasible restart is chosen by cost under both rules
        return {"rechosen": "unchanged", "rechosen_coverage_newton": float(r["coverage"])}
    cands = []
    for c in r["candidates"]:
        xy = np.asarray(c["pusher_xy"], dtype=np.float64)
        spec = build_push_problem(scene, dyn, int(c["pushes"]), cfg)
        _, cov = execute_in_model(spec.problem, dyn, scene, _pusher_poses(scene, xy))
        for b in rollout_eligible(cov, c.get("violation_other"), cfg.select_slack):
            cands.append((*rollout_key(cov[b], c["violation"][b]), int(c["pushes"]), int(b), float(cov[b]), xy[b]))
    if not cands:  # none eligible: the rollout choice falls back to the least violating plan, the row's
        return {"rechosen": "unchanged", "rechosen_coverage_newton": float(r["coverage"])}
    _, _, pushes, b, cov, xy = min(cands, key=lambda c: c[:4])
    res = sim_check.check_push_plan(scene.check_dict(), xy, pusher_xy0=scene.pusher_xy0, dt=float(cfg.dt))
    return {"rechosen": "rollout", "rechosen_pushes": pushes, "rechosen_restart": b, "rechosen_coverage_model": cov,
            "rechosen_coverage_newton": float(res.coverage), "rechosen_candidates": len(cands)}


def scene_row(settings: dict, r: dict, dyn, again: bool = False) -> dict:
    """The drift / model split of one finished row (see the module docstring); ``again``: with :func:`rechoose`."""
    from warp_sdf.planning.evaluate import eval_scene, scene_config
    from warp_sdf.planning.push import build_push_problem, rollout_push

    scene = eval_scene(settings, r["index"])
    cfg = scene_config(settings, dyn)
    t0 = time.perf_counter()
    xy = np.asarray(r["pusher_xy"], dtype=np.float64)  # (N, 2), the observed start not included
    spec = build_push_problem(scene, dyn, int(r["push_phases"]), cfg)
    qo, rms = rollout_push(spec.problem, dyn, _pusher_poses(scene, xy[None]))  # the fits' RMS too
    model = qo[0, -1].double().cpu().numpy()
    planned, newton = np.asarray(r["predicted_final_pose"]), np.asarray(r["simulated_final_pose"])
    drift, err = pose_error(planned, model), pose_error(model, newton)
    return {"index": int(r["index"]), "push_phases": int(r["push_phases"]), "violation": float(r["violation"]),
            "coverage_newton": float(r["coverage"]), "coverage_planned": float(scene.coverage(planned)),
            "coverage_model": float(scene.coverage(model)), "drift_mm": drift[0], "drift_rad": drift[1],
            "model_mm": err[0], "model_rad": err[1], "planned_mm": pose_error(planned, newton)[0],
            "fit_rms_mm_max": 1000.0 * float(rms.max()),
            **(rechoose(r, dyn, scene, cfg) if again else {}), "seconds": time.perf_counter() - t0}


def analyse(path: Path, recheck: Path | None = None) -> None:
    last = {}
    for line in path.read_text().splitlines():
        if line.strip():
            d = json.loads(line)
            last[d["index"]] = d  # a scene done again (with --rechoose) counts once, its last row
    rows = [last[i] for i in sorted(last)]
    if not rows:
        print(f"{path}: no rows")
        return
    if recheck is not None:
        # the evaluation's own Newton coverages replaced by this machine's (scripts/recheck_newton.py): the paper's
        # rule and the re-made choice (executed here) then compare on one Newton; scenes not rechecked are dropped
        from warp_sdf.planning._runner import read_rows

        here = {d["index"]: d["coverage_here"] for _, d in read_rows(recheck)}
        rows = [dict(r, coverage_newton=here[r["index"]],
                     **({"rechosen_coverage_newton": here[r["index"]]} if r.get("rechosen") == "unchanged" else {}))
                for r in rows if r["index"] in here]
        print(f"(Newton coverages: this machine's re-execution, {Path(recheck).name}; the pose errors are still "
              f"against the rows' own check)")
    med = lambda k, rs: float(np.median([r[k] for r in rs])) if rs else float("nan")  # noqa: E731
    print(f"{path.name}: {len(rows)} scenes")
    print(f"  planned vs Newton: median {med('planned_mm', rows):.1f} mm")
    print(f"  drift (planned vs the model's execution): median {med('drift_mm', rows):.1f} mm, "
          f"{med('drift_rad', rows):.3f} rad")
    print(f"  model (its execution vs Newton): median {med('model_mm', rows):.1f} mm, {med('model_rad', rows):.3f} rad")
    print(f"  coverage medians: planned {100 * med('coverage_planned', rows):.1f} %, the model's execution "
          f"{100 * med('coverage_model', rows):.1f} %, Newton {100 * med('coverage_newton', rows):.1f} %")
    miss = [r for r in rows if r["coverage_newton"] < 0.9]
    planned_ok = [r for r in miss if r["coverage_planned"] >= 0.9]
    model_ok = [r for r in planned_ok if r["coverage_model"] >= 0.9]
    print(f"  misses (< 90 % in Newton): {len(miss)}; of them planned in the goal: {len(planned_ok)}, of those the "
          f"model's own execution also in the goal (the model's miss): {len(model_ok)}, not (the planner's drift): "
          f"{len(planned_ok) - len(model_ok)}")
    again = [r for r in rows if "rechosen" in r]
    if again:
        changed = [r for r in again if r["rechosen"] == "rollout"]
        new = [r["rechosen_coverage_newton"] for r in again]
        better = sum(r["rechosen_coverage_newton"] > r["coverage_newton"] + 0.01 for r in again)
        worse = sum(r["rechosen_coverage_newton"] < r["coverage_newton"] - 0.01 for r in again)
        print(f"  the rollout choice among the same restarts ({len(again)} scenes, {len(changed)} chosen by it, the "
              f"rest feasible or without an eligible restart): Newton median {100 * float(np.median(new)):.1f} %, "
              f"mean {100 * float(np.mean(new)):.1f} % (the paper's rule: "
              f"{100 * med('coverage_newton', again):.1f} / {100 * float(np.mean([r['coverage_newton'] for r in again])):.1f} %), "
              f"better on {better}, worse on {worse}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", default=None, help="an eval push-plan OUT.scenes.jsonl")
    ap.add_argument("--out", required=True, help="the study's rows (JSON lines, resumable)")
    ap.add_argument("--model", default=None, help="the model to load (default: the rows' settings)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--rechoose", action="store_true",
                    help="also the rollout choice among the row's restarts, executed in Newton")
    ap.add_argument("--analyse", action="store_true", help="only summarise --out")
    ap.add_argument("--recheck", default=None, type=Path,
                    help="with --analyse: the rows' plans re-executed here (scripts/recheck_newton.py OUT)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.analyse:
        analyse(out, args.recheck)
        return 0
    if not args.rows:
        ap.error("--rows is needed unless --analyse")
    import torch

    from warp_sdf.planning.commands import load_model

    if args.threads:
        torch.set_num_threads(int(args.threads))
    from warp_sdf.planning.evaluate import finished_rows

    settings, done_rows = finished_rows(args.rows)
    rows = [r for _, r in sorted(done_rows.items()) if not r.get("error") and "pusher_xy" in r]
    if not rows:
        print(f"{args.rows}: no finished rows", file=sys.stderr)
        return 1
    if args.rechoose:
        if settings.get("select", "violation") != "violation":
            ap.error(f"--rechoose re-makes the rollout choice among the restarts of the paper's rule; {args.rows} was "
                     f"chosen by {settings['select']!r} already")
        rows = [r for r in rows if "candidates" in r]  # rows from before the restarts were kept cannot be re-chosen
        if not rows:
            print(f"{args.rows}: no row keeps its restarts (candidates)", file=sys.stderr)
            return 1
    if settings.get("device", "cpu") != "cpu":
        settings = {k: v for k, v in settings.items() if k != "device"}  # the model runs here on the CPU
    key = rows[0].get("key")  # the evaluation's settings key: a study file holds the rows of one evaluation
    done = set()
    if out.exists():  # resumable; rows without the re-choice are done again when it is asked for
        old = [json.loads(l) for l in out.read_text().splitlines() if l.strip()]
        other = {d.get("key") for d in old} - {key}
        if other:
            ap.error(f"{out} holds the study of another evaluation (settings key {sorted(map(str, other))}, these rows "
                     f"{key}): give another --out")
        done = {d["index"] for d in old if "rechosen" in d or not args.rechoose}
    if settings["model"] == "default":  # rows from before F_rigid became the default: the planning F_flow
        settings = dict(settings, model="plan")
    dyn = load_model(args.model or settings["model"], "cpu")
    todo = [r for r in rows if r["index"] not in done]
    print(f"{len(todo)} scenes to execute in {dyn.describe()} ({len(done)} done)", file=sys.stderr)
    with out.open("a") as f:
        for i, r in enumerate(todo):
            row = dict(scene_row(settings, r, dyn, again=args.rechoose), key=key)
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(f"  [{i + 1}/{len(todo)}] scene {row['index']}: drift {row['drift_mm']:.1f} mm, model "
                  f"{row['model_mm']:.1f} mm, coverage planned / model / Newton {100 * row['coverage_planned']:.0f} / "
                  f"{100 * row['coverage_model']:.0f} / {100 * row['coverage_newton']:.0f} %", file=sys.stderr)
    analyse(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
