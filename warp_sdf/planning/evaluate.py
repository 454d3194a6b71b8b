"""``warp-sdf eval push-plan``: the paper's pushing evaluation (Fig. 3), measured here.

    warp-sdf eval push-plan --scenes N --seed S [--shape box|l_shape] [--model flow|direct|plan|direct_plan|rigid|rigid_pose|flow_bw|CKPT]
        --json OUT [--report DIR] [--workers N | --ray] [--no-collision] [--no-contact] [--obstacle]

Scenes ``0 .. N-1`` of the generator stream ``S``
(:func:`~warp_sdf.planning.scenes.sample_push_scene`) are planned and executed in Newton,
one result per scene: goal coverage of the footprint at the simulated final pose, the
verdict, the plan's constraint violation, planning time, push phases. Each result is
appended to ``OUT.scenes.jsonl`` as it finishes; rerunning the same command skips the
scenes already there (a different model or setting in the same file is refused), so an
interrupted evaluation resumes where it stopped. ``OUT`` gets the summary (median,
mean, quartiles of coverage, share solved, times); ``--report DIR`` a markdown report
with a box plot of coverage per shape like the paper's Fig. 3 (``--compare`` adds other
finished evaluations' JSON to the same plot). ``--obstacle`` puts a box obstacle beside each
scene's way to the goal (:func:`~warp_sdf.planning.scenes.place_obstacle`; paper 7.2.5, no new
model); rows then also say how close the pusher came to it and whether it went in.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from warp_sdf.errors import UsageError
from warp_sdf.planning._runner import WORKER, read_done, run_scenes, settings_key

__all__ = ["add_arguments", "run", "evaluate_push_plans", "summarise", "breakdown", "write_report", "finished_rows"]

#: the paper's Fig. 3 medians (coverage), for the report
PAPER_MEDIANS = {("flow", "box"): 0.997, ("flow", "l_shape"): 0.984, ("direct", "box"): 0.966,
                 ("direct", "l_shape"): 0.915}

#: a scene whose Newton coverage is below this is a *miss* in the summary's breakdown
MISS_BELOW = 0.9


def _settings(args) -> dict:
    from warp_sdf.planning.commands import default_model, judge_name, outer_iterations, plan_choice, prefer_fewer

    # the model as resolved: rows of runs whose "model" says "default" (the default before F_rigid) resume
    # only under their own settings, never under today's default
    out = {"seed": int(args.seed), "shape": args.shape, "model": args.model or default_model(),
           "use_collision": not args.no_collision, "use_contact": not args.no_contact,
           "max_pushes": int(args.max_pushes)}
    if getattr(args, "obstacle", False):
        out["obstacle"] = True  # only when set: runs without it keep their settings (and resume)
    select, shoot = plan_choice(args)
    if select != "violation":
        out["select"] = select  # likewise only when not the paper's rule
    if shoot:
        out["shoot"] = shoot
        # a solution is not traded for a shot plan that is not one (push.shot_lost_solution, 2026-12-24): rows of
        # the earlier shooting do not resume under it
        out["shoot_keeps_solutions"] = True
    fewer = prefer_fewer(args, select)
    if fewer:
        out["prefer_fewer"] = fewer  # only when set: earlier rows keep their settings (and resume)
    judge = judge_name(args, select)
    if judge:
        out["judge"] = judge  # likewise
    graph = getattr(args, "cuda_graph", None)
    if graph:
        # only when set: the graphed planner's iterates differ from the eager one's by rounding, so its rows are
        # its own (and earlier rows keep their settings)
        out["cuda_graph"] = str(graph)
    outer = outer_iterations(args)
    if outer is not None:
        out["outer_iterations"] = outer  # likewise
    device = getattr(args, "device", "cpu") or "cpu"
    if device != "cpu":
        out["device"] = device  # as for the hang evaluation: CPU runs keep their settings (and resume)
    return out


def eval_scene(settings: dict, index: int):
    """Scene ``index`` of an evaluation's stream (with its obstacle, if the settings ask for one)."""
    from warp_sdf.planning.scenes import place_obstacle, sample_push_scene

    scene = sample_push_scene(settings["seed"], index, kind=settings["shape"])
    return place_obstacle(scene, settings["seed"]) if settings.get("obstacle") else scene


# --------------------------------------------------------------------------- one scene (also in workers)

def _model():
    if "model" not in WORKER:
        from warp_sdf.planning.commands import load_model

        WORKER["model"] = load_model(WORKER.get("model_name"), WORKER.get("device", "cpu"))
    return WORKER["model"]


def _judge(settings: dict):
    """The settings' judge model (None without one), loaded once per process."""
    name = settings.get("judge")
    if not name:
        return None
    if WORKER.get("judge_name") != name:
        from warp_sdf.planning.commands import load_model

        WORKER["judge"], WORKER["judge_name"] = load_model(name, settings.get("device", "cpu")), name
    return WORKER["judge"]


def scene_config(settings: dict, dynamics):
    """The planner's config of an evaluation's settings (:func:`~warp_sdf.planning.pipeline.config_for`)."""
    from warp_sdf.planning.commands import CUDA_GRAPH_PARTS
    from warp_sdf.planning.pipeline import config_for

    shoot_graph, solver_graph = CUDA_GRAPH_PARTS.get(settings.get("cuda_graph"), (False, False))
    return config_for(dynamics, use_collision=settings["use_collision"], use_contact=settings["use_contact"],
                      max_push_phases=settings["max_pushes"], select=settings.get("select", "violation"),
                      shoot_iterations=int(settings.get("shoot", 0)),
                      # rows of the shooting before 2026-12-24 replan with their own rule
                      shoot_keeps_solutions=bool(settings.get("shoot_keeps_solutions", not settings.get("shoot"))),
                      prefer_fewer=float(settings.get("prefer_fewer", 0.0)),
                      cuda_graph=shoot_graph, solver_graph=solver_graph,
                      outer_iterations=settings.get("outer_iterations"))


def _solve_scene(job: tuple) -> dict:
    """One scene: plan, execute, the JSON row (never raises for an unsolvable scene)."""
    settings, index = job
    from warp_sdf.planning.pipeline import plan_and_check
    from warp_sdf.sim.check import newton_probe

    scene = eval_scene(settings, index)
    WORKER["device"] = settings.get("device", "cpu")
    dyn = _model()
    cfg = scene_config(settings, dyn)
    t0 = time.perf_counter()
    try:
        out = plan_and_check(scene, dyn, cfg, model=dyn.describe(), device=settings.get("device", "cpu"),
                             judge=_judge(settings))
    except Exception as e:  # a failure of one scene is a result, not the end of the evaluation
        return {"index": int(index), "kind": scene.shape.kind, "error": f"{type(e).__name__}: {e}",
                "coverage": 0.0, "seconds": time.perf_counter() - t0}
    p = out.plan
    row = {"index": int(index), "kind": scene.shape.kind, "coverage": out.coverage, "verdict": p.verdict,
           "solved": p.solved, "violation": p.violation, "cost": p.cost, "push_phases": len(p.phases) // 2,
           "constraints": p.constraints, "rollout_coverage": p.rollout_coverage,
           **({} if np.isnan(p.judge_coverage) else {"judge_coverage": p.judge_coverage}),
           "predicted_final_pose": p.predicted_final_pose.tolist(),
           "simulated_final_pose": out.check.final_pose.tolist(), "plan_seconds": out.plan_seconds,
           "check_seconds": out.check_seconds, "seconds": time.perf_counter() - t0,
           "pusher_xy": p.pusher_xy.tolist(), "candidates": candidates(p),
           # this process's Newton, fingerprinted right after the check: rows from two machines compare only where
           # their probes agree (scripts/recheck_newton.py)
           "newton_probe": newton_probe()}
    if scene.obstacles:
        row.update(obstacles=[o.to_dict() for o in scene.obstacles], pusher_clearance=out.check.pusher_clearance,
                   object_in_obstacle=out.check.object_in_obstacle, obstacle_hit=out.check.obstacle_hit)
    return row


def candidates(plan) -> list:
    """Every restart of every node of ``plan``, for studies of the choice among them without replanning:
    per node its push count and, per restart, the violation, the violation of the terms other than H_F
    and H_g (the rollout choice's filter), the model's execution coverage and final pose (None: not
    executed), which restarts are shot paths (``shot``, where any) and how many shot paths gave way to the
    solution they were shot from (``shot_kept_seed``, where any), and the pusher path (0.01 mm)."""
    out = []
    for node, c in zip(plan.nodes, plan.candidates):
        pose = [None if not np.all(np.isfinite(p)) else [float(v) for v in p] for p in c["rollout_final_pose"]]
        out.append({"pushes": len(node["phases"]) // 2, "feasible": node["feasible"], "violation": node["violation"],
                    "violation_other": node.get("violation_other"), "rollout_coverage": node["rollout_coverage"],
                    **({"judge_coverage": node["judge_coverage"]} if "judge_coverage" in node else {}),
                    # which restarts are shot paths, and how many shot paths gave way to their seed (a solution)
                    **({"shot": node["shot"]} if "shot" in node else {}),
                    **({"shot_kept_seed": int(node["timing"]["shot_kept_seed"])}
                       if node.get("timing", {}).get("shot_kept_seed") else {}),
                    "rollout_final_pose": pose,
                    "pusher_xy": np.round(np.asarray(c["pusher_xy"], dtype=np.float64), 5).tolist()})
    return out


def _model_describe(model: str | None) -> str:
    from warp_sdf.planning.commands import load_model

    return load_model(model).describe()


# --------------------------------------------------------------------------- the evaluation


def legacy_settings(settings: dict) -> dict | None:
    """The same evaluation as spelled before the commands' default became F_rigid (``"model": "default"``,
    the planning F_flow with the paper's rule), or None if ``settings`` is not that planner."""
    if settings.get("model") != "plan" or "select" in settings or "shoot" in settings:
        return None
    return dict(settings, model="default")


def finished_rows(path) -> tuple:
    """``(settings, index -> row)`` of an evaluation's rows file (``OUT.scenes.jsonl``), finished or not: the
    settings of its newest row (rows of an earlier spelling of them count too, as on resume) and the last row of
    each finished scene (:func:`~warp_sdf.planning._runner.read_done`: an out-of-memory row is not a result).
    ``(None, {})`` for a file without rows."""
    from warp_sdf.planning._runner import read_rows

    last = None
    for _, last in read_rows(Path(path)):
        pass
    if last is None:
        return None, {}
    settings = last["settings"]
    return settings, read_done(Path(path), last["key"], _legacy_keys(settings))


def _legacy_keys(settings: dict) -> tuple:
    """The row keys that also resume ``settings`` (those of :func:`legacy_settings`, if any)."""
    legacy = legacy_settings(settings)
    return () if legacy is None else (settings_key(legacy),)


def evaluate_push_plans(settings: dict, scenes: int, out_json: Path, *, workers: int = 1, use_ray: bool = False,
                        progress: bool = True, threads: int | None = None) -> list:
    """Plan and execute scenes ``0 .. scenes-1``; rows appended to ``OUT.scenes.jsonl`` as they finish."""
    # "default" in the settings of runs before the default became F_rigid meant the planning-time F_flow with
    # the paper's rule: such rows resume `--model plan --select violation` (and a file of them, its own settings)
    model = "plan" if settings["model"] == "default" else settings["model"]

    def postfix(done, row):
        cov = [r["coverage"] for r in done.values()]
        return {"median": f"{100 * float(np.median(cov)):.1f}%", "last": f"{100 * row['coverage']:.1f}%"}

    done = run_scenes(settings, range(int(scenes)), Path(str(out_json) + ".scenes.jsonl"), _solve_scene,
                      model, workers=workers, use_ray=use_ray, progress=progress, also_keys=_legacy_keys(settings),
                      threads=threads,
                      desc="eval push-plan", postfix=postfix)
    return [done[i] for i in sorted(done) if i < int(scenes)]


def summarise(rows: list, settings: dict, model: str) -> dict:
    cov = np.array([r["coverage"] for r in rows], dtype=np.float64)
    out = {"settings": settings, "model": model, "scenes": len(rows)}
    if len(rows) == 0:
        return out
    by_kind = {}
    for kind in sorted({r["kind"] for r in rows}):
        c = np.array([r["coverage"] for r in rows if r["kind"] == kind])
        by_kind[kind] = {"scenes": int(len(c)), "median": float(np.median(c)), "mean": float(c.mean()),
                         "q25": float(np.quantile(c, 0.25)), "q75": float(np.quantile(c, 0.75)),
                         "min": float(c.min()), "share_ge_95": float((c >= 0.95).mean())}
    t = np.array([r.get("plan_seconds", r["seconds"]) for r in rows])
    out.update({"coverage_median": float(np.median(cov)), "coverage_mean": float(cov.mean()),
                "coverage_q25": float(np.quantile(cov, 0.25)), "coverage_q75": float(np.quantile(cov, 0.75)),
                "share_ge_95": float((cov >= 0.95).mean()),
                "solved_share": float(np.mean([bool(r.get("solved")) for r in rows])),
                "two_push_share": float(np.mean([r.get("push_phases") == 2 for r in rows])),
                "errors": int(sum("error" in r for r in rows)),
                "plan_seconds_median": float(np.median(t)), "plan_seconds_mean": float(t.mean()),
                "by_kind": by_kind})
    out.update(breakdown(rows))
    probes = sorted({tuple(r["newton_probe"]) for r in rows if r.get("newton_probe")})
    if probes:  # whose Newton checked the plans (rows before the probe carry none)
        from warp_sdf.sim.check import newton_matches_reference

        out.update(newton_probes=[list(p) for p in probes],
                   newton_matches_reference=all(newton_matches_reference(p) for p in probes))
    hit = [r["obstacle_hit"] for r in rows if "obstacle_hit" in r]
    if hit:
        out.update(obstacle_hit_share=float(np.mean(hit)),
                   pusher_clearance_min=float(min(r["pusher_clearance"] for r in rows if "pusher_clearance" in r)))
    return out


def breakdown(rows: list) -> dict:
    """Where coverage is lost: by the plan's push phases, and whom a miss is due to.

    ``by_pushes``: coverage (scenes, median, mean) of the one- and the two-push plans. ``misses``: scenes
    below :data:`MISS_BELOW` in Newton; ``misses_judged``: those whose row holds the model's own open-loop
    execution of the plan (``rollout_coverage``: rows of ``--select rollout``); ``misses_model``: of
    those, the ones the model itself put at least :data:`MISS_BELOW` into the goal, i.e. the planner
    did what the model said would work and the model was wrong about Newton. The rest of the judged
    misses are the planner's (no plan the model expected to work was found).
    """
    by_pushes = {}
    for n in sorted({int(r["push_phases"]) for r in rows if r.get("push_phases")}):
        c = np.array([r["coverage"] for r in rows if r.get("push_phases") == n], dtype=np.float64)
        by_pushes[str(n)] = {"scenes": int(len(c)), "median": float(np.median(c)), "mean": float(c.mean())}
    miss = [r for r in rows if r["coverage"] < MISS_BELOW]
    judged = [r for r in miss if r.get("rollout_coverage") is not None and np.isfinite(r["rollout_coverage"])]
    return {"by_pushes": by_pushes, "misses": len(miss), "misses_judged": len(judged),
            "misses_model": int(sum(r["rollout_coverage"] >= MISS_BELOW for r in judged))}


def write_report(summaries: list, rows_of: list, report: Path, note: str = "") -> Path:
    """Markdown report and a Fig. 3-style box plot of coverage per (evaluation, shape); ``note``: a paragraph
    after the coverage's definition (e.g. whose Newton the coverages are)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    report.mkdir(parents=True, exist_ok=True)
    data, labels = [], []
    for s, rows in zip(summaries, rows_of):
        name = _label(s, short=True)
        for kind in sorted({r["kind"] for r in rows}):
            data.append([100 * r["coverage"] for r in rows if r["kind"] == kind])
            labels.append(f"{name}\n{kind} (n={len(data[-1])})")
    fig, ax = plt.subplots(figsize=(max(5, 2.4 * len(data)), 4.5), dpi=110)
    if data:
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
    ax.set_ylabel("goal coverage [%] (Newton, open loop)")
    ax.set_ylim(-2, 102)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Goal coverage after execution (cf. paper Fig. 3)", fontsize=10)
    fig.tight_layout()
    png = report / "coverage_boxplot.png"
    fig.savefig(png)
    plt.close(fig)
    lines = ["# Pushing evaluation (warp-sdf eval push-plan)", "",
             "Coverage: fraction of the object's footprint inside the goal at the final pose of the plan "
             "executed open loop in Newton.", "", *([note, ""] if note else []), "![coverage](coverage_boxplot.png)", "",
             "| evaluation | shape | scenes | median | mean | q25 | q75 | >= 95 % | paper median |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        for kind, k in (s.get("by_kind") or {}).items():
            form = _kind_of_model(s)
            paper = PAPER_MEDIANS.get((form, kind))
            ref = "" if paper is None else f"{100 * paper:.1f} %"
            if paper is None and (PAPER_MEDIANS.get(("flow", kind)) is not None):  # not a paper model: its F_flow
                ref = f"({100 * PAPER_MEDIANS[('flow', kind)]:.1f} %, F_flow)"
            lines.append(f"| {_label(s)} | {kind} | {k['scenes']} | {100 * k['median']:.1f} % | {100 * k['mean']:.1f} % "
                         f"| {100 * k['q25']:.1f} % | {100 * k['q75']:.1f} % | {100 * k['share_ge_95']:.0f} % | {ref} |")
    lines += ["", "| evaluation | solved (planner) | two pushes | plan time median [s] | mean [s] |",
              "|---|---|---|---|---|"]
    for s in summaries:
        if s.get("scenes"):
            lines.append(f"| {_label(s)} | {100 * s['solved_share']:.0f} % | {100 * s['two_push_share']:.0f} % | "
                         f"{s['plan_seconds_median']:.1f} | {s['plan_seconds_mean']:.1f} |")
    lines += ["", f"Where coverage is lost: coverage by the plan's push phases; misses are scenes below "
              f"{100 * MISS_BELOW:.0f} % in Newton, and 'the model's' those of them whose plan the model's own "
              f"open-loop execution put at least {100 * MISS_BELOW:.0f} % into the goal (the model was wrong, "
              f"not the planner; the others are the planner's: its object drifted within H_F's tolerance; only rows "
              f"with that execution: the rollout choice's, and the paper's rule's since it is recorded there too).", "",
              "| evaluation | one push: scenes, median, mean | two pushes: scenes, median, mean | misses "
              "| of them the model's |", "|---|---|---|---|---|"]

    def pushes(s, n):
        k = (s.get("by_pushes") or {}).get(n)
        return "" if k is None else f"{k['scenes']}, {100 * k['median']:.1f} %, {100 * k['mean']:.1f} %"
    for s in summaries:
        if s.get("scenes"):
            judged = f"{s['misses_model']} of {s['misses_judged']}" if s["misses_judged"] else "(not recorded)"
            lines.append(f"| {_label(s)} | {pushes(s, '1')} | {pushes(s, '2')} | {s['misses']} of {s['scenes']} "
                         f"| {judged} |")
    lines += ["", "Settings: " + "; ".join(f"{_label(s)}: {json.dumps(s['settings'])}, model {s['model']}"
                                            for s in summaries), ""]
    md = report / "report.md"
    md.write_text("\n".join(lines))
    return md


def _kind_of_model(s: dict) -> str:
    """The model's form from its description ("flow model ...", "direct ...", "rigid ...")."""
    m = s.get("model", "")
    return m.split()[0] if m else "flow"


def _label(s: dict, short: bool = False) -> str:
    st = s["settings"]
    abl = "" if st["use_collision"] and st["use_contact"] else " (no " + "/".join(
        n for n, on in (("H_coll", st["use_collision"]), ("H_PoC", st["use_contact"])) if not on) + ")"
    if st.get("obstacle"):
        abl += ", with an obstacle"
    if st.get("select", "violation") != "violation":
        abl += f", {st['select']} choice"
    if st.get("shoot"):
        abl += f", shoot {st['shoot']}" + ("" if st.get("shoot_keeps_solutions") else " (the rule before 2026-12-24)")
    if st.get("prefer_fewer"):
        abl += f", fewer pushes at {st['prefer_fewer']:g}"
    if st.get("outer_iterations"):
        abl += f", {st['outer_iterations']} outer iterations"
    if st.get("judge"):
        abl += f", judge {Path(st['judge']).stem if str(st['judge']).endswith('.pt') else st['judge']}"
    model = Path(st["model"]).stem if str(st["model"]).endswith(".pt") else st["model"]
    if model == "default":  # runs before the default became F_rigid: the planning-time F_flow
        model = "plan"
    if short:
        return f"{model}{abl}"
    shape = f", {st['shape']} scenes" if st.get("shape") else ""
    return f"{model}{abl} (seed {st['seed']}{shape})"


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    parser.add_argument("--scenes", type=int, required=True, help="evaluation scenes 0..N-1 of the stream")
    parser.add_argument("--seed", type=int, required=True, help="the scene stream's seed")
    parser.add_argument("--shape", default=None, choices=["box", "l_shape", "t_shape", "pentagon", "star"],
                        help="object kind (default: box or L-shape, equally likely); t_shape, pentagon and "
                             "star are out of distribution")
    parser.add_argument("--model", default=None, help="flow, direct, plan, direct_plan, rigid, rigid_pose, flow_bw or a checkpoint path (default: "
                                                     "rigid_pose; the paper's F_flow: plan on the 70 x 70 planning grid, flow "
                                                     "in the paper's 140 x 140 configuration; flow and direct cost ~4x per "
                                                     "step: a GPU's models; on CUDA one planner holds up to ~30 GB with them)")
    parser.add_argument("--max-pushes", type=int, default=2, choices=[1, 2])
    parser.add_argument("--no-collision", action="store_true", help="ablation (paper sec. D): without H_coll")
    parser.add_argument("--no-contact", action="store_true", help="ablation (paper sec. D): without H_PoC")
    parser.add_argument("--obstacle", action="store_true",
                        help="generalisation (paper 7.2.5): a box obstacle beside each scene's way to the goal "
                             "(scenes.place_obstacle); the planner keeps object and pusher out of it")
    parser.add_argument("--json", required=True, metavar="OUT", help="summary; per-scene rows in OUT.scenes.jsonl")
    parser.add_argument("--report", default=None, metavar="DIR", help="markdown report and box plot")
    parser.add_argument("--compare", action="append", default=[], metavar="OTHER.json",
                        help="other finished evaluations to put in the same report")
    from warp_sdf.planning.commands import (add_cuda_graph_argument, add_judge_argument, add_outer_iterations_argument,
                                            add_plan_choice_arguments, add_prefer_fewer_argument)

    add_plan_choice_arguments(parser)
    add_prefer_fewer_argument(parser)
    add_judge_argument(parser)
    add_outer_iterations_argument(parser)
    add_cuda_graph_argument(parser)
    parser.add_argument("--device", default="cpu",
                        help="torch device of the planner (cpu, cuda, cuda:N); Newton's check stays on the CPU")
    parser.add_argument("--workers", type=int, default=1, help="scenes in parallel (processes)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads per process (default: all cores with one worker, else 1 per worker)")
    parser.add_argument("--ray", action="store_true", help="run scenes as Ray tasks")
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    if args.scenes < 1:
        raise UsageError("--scenes must be at least 1")
    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.threads is not None and args.threads < 1:
        raise UsageError("--threads must be at least 1")
    from warp_sdf.training.train import resolve_device

    args.device = str(resolve_device(args.device))  # a missing GPU or an unknown name is refused here
    settings = _settings(args)
    model = _model_describe(args.model)  # also fails on a bad checkpoint before any worker starts
    out = Path(args.json)
    rows = evaluate_push_plans(settings, args.scenes, out, workers=args.workers, use_ray=args.ray,
                               progress=not args.no_progress, threads=args.threads)
    summary = summarise(rows, settings, model)
    from warp_sdf.sim.storage import json_safe

    out.write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False))
    print(f"eval push-plan: {summary['scenes']} scenes, median coverage {100 * summary['coverage_median']:.1f} %, "
          f"mean {100 * summary['coverage_mean']:.1f} %, >= 95 %: {100 * summary['share_ge_95']:.0f} %, "
          f"planner solved {100 * summary['solved_share']:.0f} %, median plan time "
          f"{summary['plan_seconds_median']:.1f} s")
    for kind, k in summary["by_kind"].items():
        print(f"  {kind}: {k['scenes']} scenes, median {100 * k['median']:.1f} %, mean {100 * k['mean']:.1f} %")
    if summary["misses_judged"]:
        print(f"  below {100 * MISS_BELOW:.0f} % in Newton: {summary['misses']} scenes; the model's own execution put "
              f"{summary['misses_model']} of {summary['misses_judged']} of them in the goal (the model's misses)")
    if "obstacle_hit_share" in summary:
        print(f"  obstacle: the pusher went > 1 mm into it in {100 * summary['obstacle_hit_share']:.0f} % of the "
              f"scenes (least clearance {1000 * summary['pusher_clearance_min']:.1f} mm)")
    if summary.get("newton_matches_reference") is False:
        from warp_sdf.sim.check import NEWTON_PROBE_REFERENCE

        print(f"warning: the plans were checked in a Newton that executes the probe push differently "
              f"({summary['newton_probes']}, reference {list(NEWTON_PROBE_REFERENCE)}): these coverages are not "
              f"comparable with docs/results.md's (scripts/recheck_newton.py re-executes the rows elsewhere)",
              file=sys.stderr)
    print(f"wrote {out} (per scene: {out}.scenes.jsonl)", file=sys.stderr)
    if args.report:
        summaries, rows_of = [summary], [rows]
        for other in args.compare:
            s = json.loads(Path(other).read_text())
            done = list(read_done(Path(other + ".scenes.jsonl"), settings_key(s["settings"]),
                                  _legacy_keys(s["settings"])).values())
            s.update(breakdown(done))  # summaries written before the breakdown existed get it too
            summaries.append(s)
            rows_of.append(done)
        md = write_report(summaries, [list(r) for r in rows_of], Path(args.report))
        print(f"wrote {md}", file=sys.stderr)
    return 0
