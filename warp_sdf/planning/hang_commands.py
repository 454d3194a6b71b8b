"""``warp-sdf plan hang`` and ``warp-sdf eval hang-plan``: mug hanging with the learned H_hang.

    warp-sdf plan hang (--seed S [--index I] | --mug-mesh FILE --hook-mesh FILE [--region ...]
                        | --scene SCENE.json | --data DIR [--split eval] --index I)
        [--model CKPT] [--method optimisation|sampling] [--restarts 20] [--starts uniform|handle|mixed|auto]
        [--prefer-handle] [--json OUT] [--rerun FILE.rrd]

    warp-sdf eval hang-plan (--data DIR [--split eval] | --scenes N --seed S) --json OUT [--report DIR]
        [--method optimisation|sampling] [--restarts R] [--model CKPT] [--kappa K] [--workers N | --ray]
        [--starts uniform|handle|mixed|auto] [--prefer-handle] [--check-restarts]

``plan hang`` optimises the mug pose (:func:`warp_sdf.planning.hang.plan_hang`, progress
per outer iteration), drops the mug in Newton from the chosen pose and prints found /
collision-free / stable / by the handle and the pose. ``eval hang-plan`` does that for
every scene of a dataset split or of a generated stream, one JSON row per scene appended
as it finishes (resumable), and summarises the paper's Table 1 metric: the share of
scenes solved (found, collision-free, stable), and the share solved by the handle.

``--check-restarts`` drops the mug from every restart's final pose (one batched Newton test),
not only from the chosen one: the rows then carry labelled poses where the optimiser stops
(``warp-sdf train hang --mined`` trains on them) and the summary says how many found restarts
hang and in how many scenes one does (the ceiling of any choice among them).

Starts (``--starts``): ``handle`` draws the optimiser's presampled starts with the hook's bar
through the handle's hole (:func:`warp_sdf.planning.hang.handle_poses`; procedural mugs and
hooks), so that it starts where a mug hangs by the handle rather than uniformly in X; ``mixed``
half of each; ``uniform`` the paper's scheme. The default, ``auto``, is ``mixed`` with
``--prefer-handle`` (the plan is a found restart that threads the handle, where one does) on
procedural scenes and ``uniform`` on meshes.

Method ``sampling`` is the paper's sampling baseline: uniform poses until H_hang <= kappa
and H_coll <= tol, with a budget of model evaluations (``--budget``; default the
optimiser's measured mean on the same model, 20 restarts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from warp_sdf.errors import UsageError

__all__ = ["add_arguments", "run", "plan_and_check_hang", "HangOutcome"]

METHODS = ("optimisation", "sampling")
#: the paper's Table 1 (share of eval scenes solved)
PAPER_TABLE1 = {("sdf", "optimisation", 20): 0.873, ("sdf", "optimisation", 1): 0.473, ("sdf", "sampling", 0): 0.689,
                ("occupancy", "sampling", 0): 0.340, ("pointcloud", "sampling", 0): 0.520}
DEFAULT_BUDGET = 400


class HangOutcome:
    """A plan and its drop test; with ``restart_checks``, the drop test of every restart's final pose."""

    def __init__(self, scene, plan, check, check_seconds: float, restart_checks=None):
        self.scene, self.plan, self.check, self.check_seconds = scene, plan, check, check_seconds
        self.restart_checks = restart_checks

    def restarts_json(self) -> dict | None:
        """Every restart's final pose, model values and drop test (None without ``check_restarts``):
        labelled poses where the optimiser stopped, what ``warp-sdf train hang --mined`` reads."""
        if self.restart_checks is None:
            return None
        p, c = self.plan, self.restart_checks
        return {"poses": np.asarray(p.poses).tolist(), "h_hang": np.asarray(p.restart_h_hang).tolist(),
                "h_coll": np.asarray(p.restart_h_coll).tolist(), "found": np.asarray(p.restart_found).tolist(),
                "success": c.success.tolist(), "collision_free": c.collision_free.tolist(),
                "by_handle": c.by_handle.tolist()}

    @property
    def collision_free(self) -> bool:
        return bool(self.check.collision_free[0]) if self.check is not None else False

    @property
    def stable(self) -> bool:
        return bool(self.check.success[0]) if self.check is not None else False

    @property
    def by_handle(self) -> bool:
        return bool(self.check.by_handle[0]) if self.check is not None else False

    @property
    def solved(self) -> bool:
        """Table 1's criterion: found by the planner, collision-free start, at rest on the hook."""
        return bool(self.plan.found and self.stable)

    def to_json(self) -> dict:
        out = {"plan": self.plan.to_json(), "scene": self.scene.to_json(), "solved": self.solved,
               "collision_free": self.collision_free, "stable": self.stable, "by_handle": self.by_handle,
               "check_seconds": self.check_seconds}
        if self.check is not None:
            out["final_pose"] = self.check.final_pose[0].tolist()
        # a plan file `warp-sdf check hang --plan` reads
        out["plan_file"] = {"task": "hang", "mug": self.scene.source.get("mug_spec"),
                            "hook": self.scene.source.get("hook_spec"), "mug_pose": self.plan.pose.tolist()}
        return out


def plan_and_check_hang(scene, model, *, method: str = "optimisation", restarts: int = 20, presample: int = 400,
                        budget: int | None = None, starts: str = "uniform", prefer_handle: bool = False,
                        kappa: float | None = None, check: bool = True, seed: int = 0, progress=None,
                        config=None, judge=None, check_restarts: bool = False) -> HangOutcome:
    """Plan a mug pose on ``scene`` with ``model`` and drop-test it in Newton.

    ``check_restarts``: drop-test every restart's final pose (one batched test, replicated
    worlds), the chosen pose's verdict taken from it (``HangOutcome.restart_checks``)."""
    from warp_sdf.planning import hang as ph
    from warp_sdf.sim.check import check_hang_plan

    if (starts in ("handle", "mixed") or prefer_handle) and method != "optimisation":
        raise UsageError("--starts handle|mixed and --prefer-handle place and choose the optimiser's restarts: they go "
                         "with --method optimisation")
    if method == "optimisation":
        cfg = config or ph.HangPlanConfig(restarts=int(restarts), presample=int(presample), seed=int(seed),
                                          starts=starts, prefer_handle=bool(prefer_handle))
        plan = ph.plan_hang(scene, model, cfg, progress=progress, judge=judge)
    elif method == "sampling":
        plan = ph.sample_hang(scene, model, budget=int(budget or DEFAULT_BUDGET), kappa=kappa, seed=int(seed))
    else:
        raise UsageError(f"--method must be one of {METHODS}, got {method!r}")
    res, secs, every = None, 0.0, None
    if check_restarts and method != "optimisation":
        raise UsageError("--check-restarts drop-tests the optimiser's restarts: it goes with --method optimisation")
    if check:
        t0 = time.perf_counter()
        if check_restarts:
            every = check_hang_plan(scene.mug, scene.hook, plan.poses, task=scene.task)
            res = every.take(plan.restart)
        else:
            res = check_hang_plan(scene.mug, scene.hook, plan.pose, task=scene.task)
        secs = time.perf_counter() - t0
    return HangOutcome(scene, plan, res, secs, every)


class HangProgress:
    """One line per outer iteration of the solver, to stderr."""

    def __init__(self, enabled: bool = True):
        self.enabled, self.t0, self._last = enabled, time.perf_counter(), None

    def __call__(self, info: dict) -> None:
        if not self.enabled or info.get("outer") == self._last:
            return
        self._last = info.get("outer")
        print(f"  [{time.perf_counter() - self.t0:6.1f} s] outer iteration {info.get('outer', 0) + 1}: "
              f"{info.get('active')} restart(s) active, best violation {info.get('best_violation', math.nan):.3g}",
              file=sys.stderr, flush=True)


def _fmt_pose(q) -> str:
    q = np.asarray(q, dtype=float)
    return f"position [{q[0]:+.4f}, {q[1]:+.4f}, {q[2]:+.4f}] m, quaternion [{q[3]:+.3f}, {q[4]:+.3f}, {q[5]:+.3f}, {q[6]:+.3f}]"


def print_hang_outcome(out: HangOutcome, stream=None) -> None:
    stream = stream or sys.stdout
    p = out.plan
    print(f"verdict: {p.verdict} ({p.method}; restart {p.restart} of {len(p.poses)}, "
          f"{int(np.sum(p.restart_found))} found; {p.evaluations} model evaluations, {p.seconds:.1f} s)", file=stream)
    print(f"  H_hang {p.h_hang:.4g} (threshold {p.h_threshold:.4g}, p(success) {math.exp(-p.h_hang):.3f}), "
          f"H_coll {p.h_coll * 1e6:.4g} cm^3 (tolerance {p.coll_tol * 1e6:.4g})", file=stream)
    print(f"  pose: {_fmt_pose(p.pose)}", file=stream)
    if out.check is not None:
        yn = {True: "yes", False: "no"}
        print(f"drop test (Newton): collision-free start {yn[out.collision_free]}, stable on the hook "
              f"{yn[out.stable]}, by the handle {yn[out.by_handle]} -> solved: {yn[out.solved]}", file=stream)


def _region(text: str | None):
    if text is None:
        return None
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise UsageError(f"--region must be x0,y0,z0,x1,y1,z1 [m], got {text!r}")
    return np.array([v[:3], v[3:]])


def scene_from_args(args):
    from warp_sdf.planning import hang as ph

    given = [n for n, v in (("--seed", args.seed), ("--mug-mesh/--hook-mesh", args.mug_mesh or args.hook_mesh),
                            ("--scene", args.scene), ("--data", args.data)) if v is not None]
    if len(given) != 1:
        raise UsageError("give one scene: --seed S, --mug-mesh F --hook-mesh F, --scene SCENE.json or --data DIR"
                         + (f" (got {', '.join(given)})" if given else ""))
    if args.seed is not None:
        return ph.sample_hang_scene(int(args.seed), int(args.index))
    if args.scene is not None:
        return ph.load_hang_scene(args.scene)
    if args.data is not None:
        from warp_sdf.training.hang import open_hang_dataset

        return ph.hang_scene_from_dataset(open_hang_dataset(args.data), args.split, int(args.index))
    if not (args.mug_mesh and args.hook_mesh):
        raise UsageError("--mug-mesh and --hook-mesh go together")
    mug = ph.load_mesh(args.mug_mesh, "mug")
    hook = ph.load_mesh(args.hook_mesh, "hook")
    return ph.make_hang_scene(mug, hook, region=_region(args.region),
                              source={"mug_spec": {"mesh": str(Path(args.mug_mesh).resolve())},
                                      "hook_spec": {"mesh": str(Path(args.hook_mesh).resolve())}})


def _device(name: str):
    """The torch device of ``--device`` (the training jobs' rule: a missing GPU or an unknown name is refused)."""
    from warp_sdf.training.train import resolve_device

    return resolve_device(name)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="a hang checkpoint, or a shipped one by name: plan (the "
                        "default, hang_plan.pt) or sdf (hang_sdf.pt, the best classifier)")
    parser.add_argument("--method", default="optimisation", choices=METHODS)
    parser.add_argument("--restarts", type=int, default=20, help="optimisation: initial poses (one batch)")
    parser.add_argument("--presample", type=int, default=400,
                        help="optimisation: uniform poses scored first, the --restarts best start the optimiser "
                             "(0: the restarts are uniform poses)")
    parser.add_argument("--starts", default="auto", choices=("auto", "uniform", "handle", "mixed"),
                        help="optimisation: where the presampled starts are drawn: uniform in X and SO(3); handle: "
                             "with the hook's bar through the handle's hole (procedural mugs and hooks); mixed: half "
                             "each; auto (default): mixed with --prefer-handle on procedural scenes, uniform on meshes")
    parser.add_argument("--prefer-handle", action="store_true",
                        help="optimisation: choose a found restart that threads the handle, if any (procedural scenes)")
    parser.add_argument("--budget", type=int, default=None,
                        help=f"sampling: model evaluations at most (default {DEFAULT_BUDGET})")
    parser.add_argument("--kappa", type=float, default=None,
                        help="sampling: accept H_hang <= kappa (default: the model's threshold)")
    parser.add_argument("--judge", default=None, metavar="CKPT",
                        help="optimisation: a second hang checkpoint that chooses among the found restarts "
                             "(default: none, the --model's least H_hang); 'sdf' is the shipped one")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default="cpu",
                        help="where rendering and the networks run (cpu, cuda, cuda:N, auto); the drop test runs "
                             "on the CPU")


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    if subcommand == "hang-plan":
        src = parser.add_argument_group("scenes")
        src.add_argument("--data", default=None, metavar="DIR", help="a hang dataset: plan its --split scenes")
        src.add_argument("--split", default="eval")
        src.add_argument("--scenes", type=int, default=None, help="generated scenes 0..N-1 of --seed (or the "
                                                                  "first N of the split)")
        src.add_argument("--seed", type=int, default=None)
        src.add_argument("--mug-mesh", default=None, metavar="FILE",
                         help="with --scenes/--seed: this mesh as the mug of every scene (the stream's hooks)")
        _common(parser)
        parser.add_argument("--json", required=True, metavar="OUT", help="summary; rows in OUT.scenes.jsonl")
        parser.add_argument("--report", default=None, metavar="DIR", help="markdown report")
        parser.add_argument("--compare", action="append", default=[], metavar="OTHER.json")
        parser.add_argument("--check-restarts", action="store_true",
                            help="optimisation: drop-test every restart's final pose, not only the chosen one; rows "
                                 "carry them (labelled poses for warp-sdf train hang --mined) and the summary the "
                                 "share of found restarts that hang and of scenes where some found restart hangs")
        parser.add_argument("--workers", type=int, default=1)
        parser.add_argument("--ray", action="store_true")
        parser.add_argument("--no-progress", action="store_true")
        return
    src = parser.add_argument_group("scene")
    src.add_argument("--seed", type=int, default=None, help="a generated scene: its seed")
    src.add_argument("--index", type=int, default=0, help="... its index (or the scene of --data's split)")
    src.add_argument("--mug-mesh", default=None, metavar="FILE", help="a mug mesh (OBJ, STL, PLY; metres, mug frame)")
    src.add_argument("--hook-mesh", default=None, metavar="FILE",
                     help="a hook mesh in the hooks' frame (post on the z axis, ground z = 0, bar towards +x)")
    src.add_argument("--region", default=None, metavar="x0,y0,z0,x1,y1,z1", help="the pose region X [m]")
    src.add_argument("--scene", default=None, metavar="SCENE.json")
    src.add_argument("--data", default=None, metavar="DIR", help="a hang dataset (with --split, --index)")
    src.add_argument("--split", default="eval")
    _common(parser)
    parser.add_argument("--no-check", action="store_true", help="plan only, no drop test")
    parser.add_argument("--json", default=None, metavar="OUT")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd")
    parser.add_argument("--quiet", action="store_true")


def record_hang_outcome(rec, out: HangOutcome) -> None:
    """The scene, every restart's initial and final pose, the chosen pose and the drop."""
    from warp_sdf import viz

    mug, hook = out.scene.mesh_of("mug"), out.scene.mesh_of("hook")
    p = out.plan
    viz.record_hang_scene(rec, "plan/restarts_initial", mug, hook, p.initial_poses)
    viz.record_hang_scene(rec, "plan/restarts_final", mug, hook, p.poses)
    for k, (h, c) in enumerate(zip(p.restart_h_hang, p.restart_h_coll)):
        viz.log_scalar(rec, "plan/plots/h_hang", float(h), step=k)
        viz.log_scalar(rec, "plan/plots/h_coll_cm3", float(c) * 1e6, step=k)
    for k, row in enumerate(p.history):
        if "best_violation" in row:
            viz.log_scalar(rec, "optimiser/best_violation", float(row["best_violation"]), step=k)
    if out.check is not None:
        viz.record_hang_scene(rec, "simulated", mug, hook, p.pose[None], success=out.check.success,
                              collision_free=out.check.collision_free, final_poses=out.check.final_pose)


def _judge(args, model):
    """The ``--judge`` model (None without the flag); refused with sampling, which chooses by threshold."""
    from warp_sdf.planning.hang import load_hang_model_for_planning

    if not getattr(args, "judge", None):
        return None
    if args.method != "optimisation":
        raise UsageError("--judge chooses among the optimiser's found restarts: it goes with --method optimisation")
    judge = load_hang_model_for_planning(args.judge, str(model.device))
    if judge.representation == "pointcloud":
        raise UsageError("--judge: a point-cloud model cannot judge (it takes no rendered SDFs); give an sdf or "
                         "occupancy checkpoint")
    return judge


def _run_plan(args) -> int:
    from warp_sdf.planning.hang import load_hang_model_for_planning

    scene = scene_from_args(args)
    model = load_hang_model_for_planning(args.model, _device(args.device))
    judge = _judge(args, model)
    print(f"plan hang: region {np.round(scene.region, 3).tolist()}, model: {model.describe()}"
          + (f", judge: {judge.describe()}" if judge else ""), file=sys.stderr)
    out = plan_and_check_hang(scene, model, method=args.method, restarts=args.restarts, presample=args.presample,
                              budget=args.budget, judge=judge, starts=args.starts, prefer_handle=args.prefer_handle,
                              kappa=args.kappa, check=not args.no_check, progress=HangProgress(not args.quiet))
    print_hang_outcome(out)
    from warp_sdf.planning.commands import write_outputs

    write_outputs(args, out, record_hang_outcome, "warp_sdf_plan_hang")
    return 0


# --------------------------------------------------------------------------- the evaluation

def _solve_scene(job: tuple) -> dict:
    settings, index = job
    from warp_sdf.planning import hang as ph
    from warp_sdf.planning._runner import WORKER

    if "model" not in WORKER:
        WORKER["model"] = ph.load_hang_model_for_planning(WORKER.get("model_name"), settings.get("device", "cpu"))
    model = WORKER["model"]
    if settings.get("judge") and "judge" not in WORKER:
        WORKER["judge"] = ph.load_hang_model_for_planning(settings["judge"], settings.get("device", "cpu"))
    judge = WORKER.get("judge")
    t0 = time.perf_counter()
    try:
        if settings.get("data"):
            from warp_sdf.training.hang import open_hang_dataset

            if "ds" not in WORKER:
                WORKER["ds"] = open_hang_dataset(settings["data"])
            scene = ph.hang_scene_from_dataset(WORKER["ds"], settings["split"], index)
        else:
            scene = ph.sample_hang_scene(settings["seed"], index)
            if settings.get("mug_mesh"):  # the stream's hook, the mesh as the mug
                scene = ph.make_hang_scene(ph.load_mesh(settings["mug_mesh"], "mug"), scene.hook,
                                           source={**scene.source, "mug_spec": {"mesh": settings["mug_mesh"]}})
        out = plan_and_check_hang(scene, model, method=settings["method"], restarts=settings["restarts"], judge=judge,
                                  presample=settings.get("presample", 0), check_restarts=bool(settings.get("check_restarts")),
                                  starts=settings.get("starts", "uniform"),
                                  prefer_handle=bool(settings.get("prefer_handle")),
                                  budget=settings["budget"], kappa=settings["kappa"], seed=index)
    except Exception as e:  # one scene's failure is a result, not the end of the evaluation
        return {"index": int(index), "error": f"{type(e).__name__}: {e}", "solved": False, "found": False,
                "seconds": time.perf_counter() - t0}
    p = out.plan
    return {"index": int(index), "found": bool(p.found), "collision_free": out.collision_free, "stable": out.stable,
            "by_handle": out.by_handle, "solved": out.solved, "solved_by_handle": bool(out.solved and out.by_handle),
            "h_hang": p.h_hang, "h_coll": p.h_coll, "restarts_found": int(np.sum(p.restart_found)),
            "evaluations": int(p.evaluations), "plan_seconds": p.seconds, "check_seconds": out.check_seconds,
            "seconds": time.perf_counter() - t0, "pose": p.pose.tolist(),
            **({"restarts": out.restarts_json()} if out.restart_checks is not None else {})}


def _settings(args, model) -> dict:
    return {"data": str(Path(args.data).resolve()) if args.data else None, "split": args.split if args.data else None,
            "seed": args.seed, "method": args.method, "restarts": int(args.restarts) if args.method == "optimisation" else 0,
            "presample": int(args.presample) if args.method == "optimisation" else 0,
            "budget": args.budget if args.method == "sampling" else None, "kappa": args.kappa,
            "model": args.model or "default", "model_kind": model.spec.get("kind"), "label": model.spec.get("label"),
            **({"judge": args.judge} if getattr(args, "judge", None) else {}),
            **({"starts": args.starts} if args.method == "optimisation" and getattr(args, "starts", "uniform") != "uniform"
               else {}),
            **({"prefer_handle": True} if args.method == "optimisation" and getattr(args, "prefer_handle", False) else {}),
            **({"check_restarts": True} if getattr(args, "check_restarts", False) else {}),
            **({"mug_mesh": str(Path(args.mug_mesh).resolve())} if getattr(args, "mug_mesh", None) else {}),
            **({"device": str(model.device)} if model.device.type != "cpu" else {})}


def summarise_hang(rows: list, settings: dict, model: str) -> dict:
    out = {"settings": settings, "model": model, "scenes": len(rows)}
    if not rows:
        return out

    def share(k):
        return float(np.mean([bool(r.get(k)) for r in rows]))

    t = np.array([r.get("plan_seconds", r["seconds"]) for r in rows])
    out.update({k + "_share": share(k) for k in ("solved", "solved_by_handle", "found", "collision_free", "stable")})
    out.update({"errors": int(sum("error" in r for r in rows)), "plan_seconds_median": float(np.median(t)),
                "plan_seconds_mean": float(t.mean()),
                "evaluations_mean": float(np.mean([r.get("evaluations", 0) for r in rows]))})
    every = [r["restarts"] for r in rows if r.get("restarts")]
    if every:  # --check-restarts: how good the found restarts are, and the ceiling of any choice among them
        hung = [np.asarray(e["found"], bool) & np.asarray(e["success"], bool) for e in every]
        found = sum(int(np.sum(e["found"])) for e in every)
        out.update({"restarts_checked": int(sum(len(e["found"]) for e in every)), "restarts_found": found,
                    "found_restart_success_share": float(sum(int(h.sum()) for h in hung) / max(found, 1)),
                    "oracle_share": float(np.mean([bool(h.any()) for h in hung]))})
    return out


def _label(s: dict) -> str:
    st = s["settings"]
    m = st["method"] + (f" ({st['restarts']} restart{'s' if st['restarts'] != 1 else ''}, "
                        f"{st.get('presample', 0)} presampled"
                        + (f", starts: {st['starts']}" if st.get("starts", "uniform") != "uniform" else "")
                        + (", handle preferred" if st.get("prefer_handle") else "") + ")"
                        if st["method"] == "optimisation" else f" (kappa {st['kappa'] or 'threshold'})")
    where = f"{Path(st['data']).name}/{st['split']}" if st.get("data") else f"seed {st['seed']}"
    if st.get("mug_mesh"):
        where += f", mug {Path(st['mug_mesh']).name}"
    return f"{st.get('model_kind')} {m}, {where}"


def write_hang_report(summaries: list, report: Path) -> Path:
    report.mkdir(parents=True, exist_ok=True)
    lines = ["# Hanging evaluation (warp-sdf eval hang-plan)", "",
             "Solved: the planner found a pose (H_hang and H_coll under their thresholds) and the mug dropped "
             "from it in Newton starts collision-free and comes to rest on the hook (paper Table 1). By the handle: "
             "solved with the hook through the handle loop.", "",
             "| row | scenes | solved | by the handle | found | collision-free | stable | evaluations | "
             "plan time median [s] | paper |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        st = s["settings"]
        key = (st.get("model_kind"), st["method"], st["restarts"] if st["method"] == "optimisation" else 0)
        paper = PAPER_TABLE1.get(key)
        lines.append(f"| {_label(s)} | {s['scenes']} | {100 * s['solved_share']:.1f} % | "
                     f"{100 * s['solved_by_handle_share']:.1f} % | {100 * s['found_share']:.1f} % | "
                     f"{100 * s['collision_free_share']:.1f} % | {100 * s['stable_share']:.1f} % | "
                     f"{s['evaluations_mean']:.0f} | {s['plan_seconds_median']:.1f} | "
                     f"{'' if paper is None else f'{100 * paper:.1f} %'} |")
    lines += ["", "Settings: " + "; ".join(f"{_label(s)}: {json.dumps(s['settings'])}, model {s['model']}"
                                            for s in summaries), ""]
    md = report / "report.md"
    md.write_text("\n".join(lines))
    return md


def _run_eval(args) -> int:
    from warp_sdf.planning._runner import run_scenes
    from warp_sdf.planning.hang import load_hang_model_for_planning

    if (args.data is None) == (args.seed is None):
        raise UsageError("give --data DIR [--split eval] or --scenes N --seed S")
    if args.seed is not None and args.scenes is None:
        raise UsageError("--seed needs --scenes N")
    if args.mug_mesh is not None:
        if args.data is not None:
            raise UsageError("--mug-mesh goes with --scenes N --seed S (generated hooks), not --data")
        from warp_sdf.planning.hang import load_mesh

        load_mesh(args.mug_mesh, "mug")  # a bad file is refused before any scene runs
    if args.scenes is not None and args.scenes < 1:
        raise UsageError("--scenes must be at least 1")
    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    # fails on a bad checkpoint or a missing device before any worker starts
    model = load_hang_model_for_planning(args.model, _device(args.device))
    _judge(args, model)  # a bad --judge is refused before any worker starts
    if args.check_restarts and args.method != "optimisation":
        raise UsageError("--check-restarts drop-tests the optimiser's restarts: it goes with --method optimisation")
    if args.method == "optimisation" and model.representation == "pointcloud":
        raise UsageError("a point-cloud model plans by sampling only: --method sampling")
    n = args.scenes
    if args.data:
        from warp_sdf.training.hang import open_hang_dataset

        ds = open_hang_dataset(args.data)
        if args.split not in ds.splits:
            raise UsageError(f"{args.data}: no split {args.split!r} (it has {ds.splits})")
        total = ds.scene_count(args.split)
        n = total if n is None else min(n, total)
    settings = _settings(args, model)
    if args.check_restarts and args.data:  # mined rows name their dataset (warp-sdf train hang --mined checks it)
        settings["dataset"] = ds.manifest["id"]
    out = Path(args.json)

    def postfix(done, row):
        return {"solved": f"{100 * np.mean([bool(r.get('solved')) for r in done.values()]):.0f}%"}

    done = run_scenes(settings, range(int(n)), Path(str(out) + ".scenes.jsonl"), _solve_scene, args.model,
                      workers=args.workers, use_ray=args.ray, progress=not args.no_progress,
                      threads=getattr(args, "threads", None), desc="eval hang-plan", postfix=postfix)
    rows = [done[i] for i in sorted(done) if i < int(n)]
    summary = summarise_hang(rows, settings, model.describe())
    from warp_sdf.sim.storage import json_safe

    out.write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False))
    print(f"eval hang-plan: {summary['scenes']} scenes, solved {100 * summary['solved_share']:.1f} % "
          f"(by the handle {100 * summary['solved_by_handle_share']:.1f} %), found {100 * summary['found_share']:.1f} %, "
          f"collision-free {100 * summary['collision_free_share']:.1f} %, stable {100 * summary['stable_share']:.1f} %, "
          f"median plan time {summary['plan_seconds_median']:.1f} s")
    if "oracle_share" in summary:
        print(f"  every restart drop-tested: {100 * summary['found_restart_success_share']:.1f} % of the "
              f"{summary['restarts_found']} found restarts hang; some found restart hangs in "
              f"{100 * summary['oracle_share']:.1f} % of the scenes")
    print(f"wrote {out} (per scene: {out}.scenes.jsonl)", file=sys.stderr)
    if args.report:
        summaries = [summary] + [json.loads(Path(o).read_text()) for o in args.compare]
        md = write_hang_report(summaries, Path(args.report))
        print(f"wrote {md}", file=sys.stderr)
    return 0


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(int(args.threads))
    if args.restarts < 1:
        raise UsageError("--restarts must be at least 1")
    if args.budget is not None and args.budget < 1:
        raise UsageError("--budget must be at least 1")
    return _run_eval(args) if args.subcommand == "hang-plan" else _run_plan(args)
