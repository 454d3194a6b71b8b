"""Which of the optimiser's found restarts should the hang planner execute? A measured comparison.

For each generated scene (``sample_hang_scene(seed, i)``, the scenes of ``warp-sdf eval hang-plan
--scenes N --seed S``), the planner runs once as in the evaluation (``plan_hang``, the default
settings, seed = scene index); then every restart's final pose is drop-tested in Newton (one
batched ``check_hang_plan``: replicated worlds), and scored by the model's success probability
averaged over small pose perturbations (``robust_success``). Choice rules over the same restarts:

* ``min_h``: the found restart of least H_hang (the planner's rule at the time of writing);
* ``robust``: the found restart of greatest perturbation-averaged success probability;
* ``any found`` (mean): what a random found restart gives;
* ``oracle``: some found restart hangs (the ceiling of any choice rule).

A scene counts as solved under a rule when the chosen restart is found and its drop test succeeds
(Table 1's criterion). Rows go to ``OUT.jsonl`` as each scene finishes (rerun to resume);
the summary table is printed and written to ``OUT``.

    python3 scripts/hang_selection_study.py --seed 3 --scenes 30 --out /work/data/t1/selection_s3.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

RULES = ("min_h", "robust", "any_found", "oracle")


def perturbed_poses(q: np.ndarray, samples: int, pos_sigma: float, rot_sigma: float, seed: int = 0) -> np.ndarray:
    """``(N, samples, 7)`` poses around each of ``q`` ``(N, 7)``: Gaussian offsets of the position
    (``pos_sigma`` [m] per axis) and of the orientation (a rotation vector of ``rot_sigma`` [rad] per
    axis, applied in the world frame)."""
    import torch

    from warp_sdf.planning.problem import _quat_exp, _quat_mul

    q = np.asarray(q, np.float64).reshape(-1, 7)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x20B,)))
    dr = rng.normal(0.0, pos_sigma, size=(len(q), samples, 3))
    dw = rng.normal(0.0, rot_sigma, size=(len(q), samples, 3))
    rot = _quat_mul(_quat_exp(torch.as_tensor(dw)), torch.as_tensor(q[:, None, 3:]).expand(-1, samples, 4)).numpy()
    return np.concatenate([q[:, None, :3] + dr, rot / np.linalg.norm(rot, axis=-1, keepdims=True)], axis=-1)


def robust_success(scene, model, q: np.ndarray, *, samples: int = 16, pos_sigma: float = 0.004,
                   rot_sigma: float = 0.08, seed: int = 0, sharpness=None, coll_tol: float | None = None) -> np.ndarray:
    """``(N,)`` the model's success probability averaged over small pose perturbations of each of
    ``q`` ``(N, 7)`` (:func:`perturbed_poses`), counting a perturbed pose that collides
    (H_coll > ``coll_tol``) as a failure: how far the predicted success extends around a pose,
    not only its value at the pose. ``samples * N`` forward passes."""
    import torch

    from warp_sdf.planning.hang import COLL_TOL, evaluate_poses

    coll_tol = COLL_TOL if coll_tol is None else coll_tol
    qs = perturbed_poses(q, samples, pos_sigma, rot_sigma, seed).reshape(-1, 7)
    h, c = evaluate_poses(scene, model, torch.as_tensor(qs), sharpness)
    p = np.exp(-h) * (c <= coll_tol)
    return p.reshape(-1, samples).mean(axis=1)


def study_scene(seed: int, index: int, model, samples: int, pos_sigma: float, rot_sigma: float) -> dict:
    from warp_sdf.planning import hang as ph
    from warp_sdf.sim.check import check_hang_plan

    scene = ph.sample_hang_scene(seed, index)
    t0 = time.perf_counter()
    plan = ph.plan_hang(scene, model, ph.HangPlanConfig(seed=index))
    t_plan = time.perf_counter() - t0
    t0 = time.perf_counter()
    robust = robust_success(scene, model, plan.poses, samples=samples, pos_sigma=pos_sigma,
                               rot_sigma=rot_sigma, seed=index)
    t_robust = time.perf_counter() - t0
    t0 = time.perf_counter()
    check = check_hang_plan(scene.mug, scene.hook, plan.poses, task=scene.task)
    t_check = time.perf_counter() - t0
    return {"index": index, "poses": plan.poses.tolist(), "found": plan.restart_found.tolist(),
            "h_coll": plan.restart_h_coll.tolist(), "h_hang": plan.restart_h_hang.tolist(),
            "robust": robust.tolist(), "success": check.success.tolist(), "by_handle": check.by_handle.tolist(),
            "collision_free": check.collision_free.tolist(), "chosen": int(plan.restart),
            "plan_seconds": t_plan, "robust_seconds": t_robust, "check_seconds": t_check}


def mirror_success(scene, model, q: np.ndarray) -> np.ndarray:
    """``(N,)`` the model's p(success) at each pose and at its mirror image in y, averaged: the
    procedural hooks and mugs are symmetric about their own xz-planes and the grid about y = 0,
    so the mirrored configuration hangs exactly when the original does (checked on the hook SDF)."""
    import torch

    from warp_sdf.planning.hang import _render

    _, hook = scene.fields_on(model.device)
    if not torch.allclose(hook, hook.flip(1), atol=0.1 * min(scene.grid.spacing)):
        raise ValueError("the hook is not symmetric about y = 0 on its grid")
    out = []
    with torch.no_grad():
        for k in range(0, len(q), 32):
            qb = torch.as_tensor(q[k:k + 32]).to(model.device)
            mug = _render(scene, qb.float())
            p1 = torch.exp(-model.energy(scene, qb, mug))
            p2 = torch.exp(-model.energy(scene, qb, mug.flip(2)))
            out.append(0.5 * (p1 + p2).cpu())
    return torch.cat(out).double().numpy()


#: extra scores of ``--rescore`` (name -> function of (scene, model, poses, index))
def _rescorers(judges=()):
    from warp_sdf.planning import hang as ph

    import torch

    def judge(other):
        def fn(scene, model, q, i):
            h, _ = ph.evaluate_poses(scene, other, torch.as_tensor(q))
            return np.exp(-h)
        return fn

    def robust(pos, rot, samples=16):
        return lambda scene, model, q, i: robust_success(scene, model, q, samples=samples, pos_sigma=pos,
                                                         rot_sigma=rot, seed=i)

    return {"mirror": lambda scene, model, q, i: mirror_success(scene, model, q),
            "robust_2mm": robust(0.002, 0.04), "robust_8mm": robust(0.008, 0.15),
            **{f"judge_{name}": judge(m) for name, m in judges}}


def choose(row: dict, key: str, sign: float = 1.0) -> int:
    """The found restart of greatest ``sign * row[key]`` (-1 if none is found)."""
    found = np.asarray(row["found"], bool)
    if not found.any():
        return -1
    idx = np.flatnonzero(found)
    return int(idx[np.argmax(sign * np.asarray(row[key], float)[idx])])


def outcomes(row: dict) -> dict:
    """Per rule: (solved, solved by the handle) for one scene's row (fractions for any_found)."""
    found = np.asarray(row["found"], bool)
    ok = found & np.asarray(row["success"], bool)
    handle = ok & np.asarray(row["by_handle"], bool)
    if not found.any():
        return {r: (0.0, 0.0) for r in RULES}
    idx = np.flatnonzero(found)
    i_h = idx[np.argmin(np.asarray(row["h_hang"])[idx])]
    i_r = idx[np.argmax(np.asarray(row["robust"])[idx])]
    out = {"min_h": (float(ok[i_h]), float(handle[i_h])), "robust": (float(ok[i_r]), float(handle[i_r])),
           "any_found": (float(ok[idx].mean()), float(handle[idx].mean())),
           "oracle": (float(ok.any()), float(handle.any()))}
    for key in row.get("extra", []):
        i = choose(row, key)
        out[key] = (float(ok[i]), float(handle[i]))
    return out


def summarise(rows: list, settings: dict) -> dict:
    per = [outcomes(r) for r in rows]
    out = {"settings": settings, "scenes": len(rows),
           "found_share": float(np.mean([any(r["found"]) for r in rows])) if rows else 0.0}
    rules = list(RULES) + [k for k in (rows[0].get("extra", []) if rows else []) if all(k in p for p in per)]
    out["rules"] = rules
    for rule in rules:
        out[rule] = {"solved_share": float(np.mean([p[rule][0] for p in per])) if per else 0.0,
                     "solved_by_handle_share": float(np.mean([p[rule][1] for p in per])) if per else 0.0}
    # how well each score ranks the found restarts' drop outcomes, pooled over scenes
    from warp_sdf.training.hang_eval import roc_auc

    f = np.concatenate([np.asarray(r["found"], bool) for r in rows]) if rows else np.zeros(0, bool)
    y = np.concatenate([np.asarray(r["success"], bool) for r in rows]) if rows else np.zeros(0, bool)
    for name, key, sign in [("h_hang", "h_hang", -1.0), ("robust", "robust", 1.0)] + \
            [(k, k, 1.0) for k in rules[len(RULES):]]:
        s = np.concatenate([np.asarray(r[key], float) for r in rows]) if rows else np.zeros(0)
        ok = f & np.isfinite(s)
        good = 0 < y[ok].sum() < ok.sum()
        out[f"auc_found_{name}"] = float(roc_auc(sign * s[ok], y[ok])) if good else None
    out["found_restarts"] = int(f.sum())
    out["found_restarts_hanging"] = int((f & y).sum())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--first", type=int, default=0, help="first scene index")
    ap.add_argument("--model", default=None, help="hang checkpoint (default: the shipped one)")
    ap.add_argument("--samples", type=int, default=16, help="perturbations per restart")
    ap.add_argument("--pos-sigma", type=float, default=0.004, help="[m]")
    ap.add_argument("--rot-sigma", type=float, default=0.08, help="[rad]")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True, help="summary JSON (rows in OUT.jsonl)")
    ap.add_argument("--judge", action="append", default=[],
                    help="with --rescore: another hang checkpoint whose p(success) is a further score (repeatable)")
    ap.add_argument("--rescore", action="store_true",
                    help="add the extra scores (mirror, robust at 2 and 8 mm) to the finished rows of OUT.jsonl "
                         "(forward passes only, written to OUT.rescored.jsonl) and summarise them")
    args = ap.parse_args(argv)

    import torch

    from warp_sdf._quiet import init_warp
    from warp_sdf.planning.hang import load_hang_model_for_planning

    torch.set_num_threads(args.threads)
    init_warp()
    model = load_hang_model_for_planning(args.model)
    # what makes a row (the scene range is not part of it: a longer run resumes a shorter one)
    settings = {"seed": args.seed, "model": args.model or "shipped",
                "samples": args.samples, "pos_sigma": args.pos_sigma, "rot_sigma": args.rot_sigma}
    out = Path(args.out)
    rows_path = Path(str(out) + ".jsonl")
    rows = {}
    if rows_path.exists():
        for line in rows_path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                # --rescore reads rows planned with another --model (the scoring model is --model)
                skip = ("scenes", "first", "model") if args.rescore else ("scenes", "first")
                if {k: v for k, v in r.get("settings", {}).items() if k not in skip} == \
                        {k: v for k, v in settings.items() if k not in skip}:
                    rows[r["index"]] = r
    if args.rescore:
        from warp_sdf.planning import hang as ph

        path = Path(str(out) + ".rescored.jsonl")
        judges = [(Path(j).parent.name if Path(j).name == "model.pt" else Path(j).stem,
                   ph.load_hang_model_for_planning(j)) for j in args.judge]
        fns = _rescorers(judges)
        done = {json.loads(x)["index"]: json.loads(x) for x in path.read_text().splitlines() if x.strip()} \
            if path.exists() else {}
        done = {i: r for i, r in done.items() if r.get("extra") == list(fns)}
        with path.open("a") as fh:
            for i in sorted(rows):
                if i in done:
                    continue
                r = dict(rows[i])
                scene = ph.sample_hang_scene(args.seed, i)
                q = np.asarray(r["poses"])
                for name, fn in fns.items():
                    r[name] = fn(scene, model, q, i).tolist()
                r["extra"] = list(fns)
                fh.write(json.dumps(r) + "\n")
                fh.flush()
                done[i] = r
                print(f"rescored scene {i}", file=sys.stderr, flush=True)
        rows = done
        out = Path(str(out) + ".rescored.json")
        todo = []
    else:
        todo = [i for i in range(args.first, args.first + args.scenes) if i not in rows]
    print(f"{len(rows)} scenes done before, {len(todo)} to go", file=sys.stderr)
    with rows_path.open("a") as fh:
        for n, i in enumerate(todo):
            r = study_scene(args.seed, i, model, args.samples, args.pos_sigma, args.rot_sigma)
            r["settings"] = settings
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            rows[i] = r
            o = outcomes(r)
            print(f"[{n + 1}/{len(todo)}] scene {i}: found {sum(r['found'])}/20, hanging "
                  f"{sum(a and b for a, b in zip(r['found'], r['success']))}; min_h {o['min_h'][0]:.0f} "
                  f"robust {o['robust'][0]:.0f} oracle {o['oracle'][0]:.0f}; plan {r['plan_seconds']:.0f} s, "
                  f"robust {r['robust_seconds']:.0f} s, drops {r['check_seconds']:.0f} s", file=sys.stderr, flush=True)
    summary = summarise([rows[i] for i in sorted(rows) if args.first <= i < args.first + args.scenes], settings)
    out.write_text(json.dumps(summary, indent=1))
    print(f"\n{summary['scenes']} scenes (seed {args.seed}), {summary['found_restarts']} found restarts of which "
          f"{summary['found_restarts_hanging']} hang")
    print(f"{'rule':<10} {'solved':>8} {'by handle':>10}")
    for rule in summary["rules"]:
        print(f"{rule:<10} {100 * summary[rule]['solved_share']:>7.1f}% {100 * summary[rule]['solved_by_handle_share']:>9.1f}%")
    print("ROC-AUC over found restarts: " + ", ".join(f"{k} {summary['auc_found_' + k]}" for k in
                                                       ["h_hang", "robust"] + summary["rules"][len(RULES):]))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
