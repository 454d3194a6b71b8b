"""``warp-sdf plan push``: plan a push with the learned dynamics, execute it in Newton, report.

    warp-sdf plan push (--scene SCENE.json | --seed S [--index I] [--shape box|l_shape|t_shape|pentagon|star])
        [--model flow|direct|plan|direct_plan|rigid|rigid_pose|flow_bw|CKPT] [--jacobian auto|groups|replicated]
        [--json OUT] [--rerun FILE.rrd] [--png FILE.png]

Prints the optimiser's progress (one line per outer iteration), then the plan's
constraint values against their tolerances, the predicted and the simulated final pose
and the goal coverage. A scene the planner cannot solve gets the verdict "infeasible"
with its least violation (and is still executed, so its coverage is measured); a bad
scene is refused with one line naming the problem.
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

__all__ = ["add_arguments", "run", "default_model", "DEFAULT_SELECT", "DEFAULT_SHOOT", "plan_choice", "load_model",
           "load_judge", "judge_name", "add_judge_argument", "add_jacobian_argument", "add_cuda_graph_argument",
           "cuda_graph_parts", "add_outer_iterations_argument",
           "outer_iterations",
           "ProgressPrinter", "print_outcome", "scene_from_args", "write_outputs"]


#: The commands' planner (``plan push``, ``eval push-plan``, ``bench plan``, ``demo``), the best measured
#: (docs/results.md, Fig. 3): F_rigid with its step supervised (:func:`default_model`, ``rigid_pose``; on 25 + 25
#: scenes of the unseen seed 51 median coverage 100 / 98.1 %, where F_rigid has 99.8 / 83.9 %), the plan chosen by
#: the model's own execution when no restart is feasible, and 30 shooting steps through the model. The paper's
#: planner is ``--model plan --select violation`` (the library's :class:`~warp_sdf.planning.push.PushConfig`
#: defaults are the paper's rule).
DEFAULT_SELECT = "rollout"
DEFAULT_SHOOT = 30


def default_model() -> str:
    """The shipped model the commands plan with by default: F_rigid with its step supervised (``rigid_pose``)
    if it ships, else F_rigid, else the planning-time F_flow, else F_flow."""
    from warp_sdf.planning.models import SHIPPED_DYNAMICS, shipped_dynamics_path

    for name in ("rigid_pose", "rigid", "plan"):
        if name in SHIPPED_DYNAMICS and shipped_dynamics_path(name).exists():
            return name
    return "flow"


def load_model(name: str | None, device: str = "cpu"):
    from warp_sdf.planning.models import load_push_dynamics

    return load_push_dynamics(name or default_model(), device=device)


class ProgressPrinter:
    """One line per outer iteration of each node (and the first step), to ``stream``."""

    def __init__(self, stream=None, enabled: bool = True):
        self.stream, self.enabled = stream, enabled  # None: sys.stderr at each print
        self.t0 = time.perf_counter()
        self._last = None

    def __call__(self, info: dict) -> None:
        if not self.enabled:
            return
        key = (info.get("pushes"), info.get("outer"))
        if key == self._last:
            return
        self._last = key
        print(f"  [{time.perf_counter() - self.t0:6.1f} s] {info.get('pushes')} push phase(s), outer iteration "
              f"{info.get('outer', 0) + 1}: {info.get('active')} restart(s) active, best violation "
              f"{info.get('best_violation', math.nan):.3g}, cost {info.get('best_cost', math.nan):.3g}",
              file=self.stream or sys.stderr, flush=True)


def _fmt_pose(p) -> str:
    p = np.asarray(p, dtype=float)
    if not np.all(np.isfinite(p)):
        return "n/a"
    return f"x {p[0]:+.4f} m, y {p[1]:+.4f} m, theta {math.degrees(p[2]):+.1f} deg"


def print_outcome(outcome, stream=None) -> None:
    """The plan's constraint table, predicted and simulated final pose and coverage (to ``stream``,
    default sys.stdout)."""
    stream = stream or sys.stdout
    plan = outcome.plan
    print(f"verdict: {plan.verdict} ({len(plan.phases) // 2} push phase(s), {len(plan.pusher_xy)} steps of "
          f"{plan.dt} s, restart {plan.restart}, {outcome.plan_seconds:.1f} s to plan)", file=stream)
    w = max([12] + [len(k) + 2 for k in plan.constraints])
    print(f"  {'constraint':<{w}}{'value':>12}{'tolerance':>12}{'violation':>11}", file=stream)
    for k in plan.constraints:
        print(f"  {k:<{w}}{plan.constraint_values[k]:>12.4g}{plan.tolerances[k]:>12.4g}{plan.constraints[k]:>11.3f}",
              file=stream)
    print(f"  max violation {plan.violation:.3f} (feasible <= 1), motion cost {plan.cost:.4g}", file=stream)
    if not plan.solved:
        print("  (no restart met every tolerance; the least violating plan is reported and executed)", file=stream)
    print(f"predicted final pose: {_fmt_pose(plan.predicted_final_pose)}", file=stream)
    if np.all(np.isfinite(plan.rollout_final_pose)):
        print(f"model rollout:        {_fmt_pose(plan.rollout_final_pose)} (coverage "
              f"{100 * plan.rollout_coverage:.1f} %)", file=stream)
    if np.isfinite(plan.judge_coverage):
        print(f"judge's rollout:      coverage {100 * plan.judge_coverage:.1f} %", file=stream)
    if outcome.check is not None:
        print(f"simulated final pose: {_fmt_pose(outcome.check.final_pose)} (Newton, open loop)", file=stream)
        print(f"coverage: {100 * outcome.coverage:.2f} % of the footprint in the goal", file=stream)
        c = outcome.check
        if c.pusher_clearance is not None:
            print(f"obstacles: the pusher's least clearance {1000 * c.pusher_clearance:.1f} mm"
                  f"{' (it went into one)' if c.obstacle_hit else ''}, at most {100 * c.object_in_obstacle:.1f} % "
                  f"of the object inside one", file=stream)


def scene_from_args(args):
    from warp_sdf.planning.scenes import load_push_scene, sample_push_scene

    if args.scene is not None:
        if args.seed is not None:
            raise UsageError("give --scene or --seed, not both")
        return load_push_scene(args.scene)
    if args.seed is None:
        raise UsageError("give a scene: --scene SCENE.json or --seed S (a generated evaluation scene)")
    return sample_push_scene(int(args.seed), int(args.index), kind=args.shape)


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    src = parser.add_argument_group("scene")
    src.add_argument("--scene", default=None, metavar="SCENE.json", help="a push scene file (docs/datasets.md)")
    src.add_argument("--seed", type=int, default=None, help="a generated evaluation scene: its seed")
    src.add_argument("--index", type=int, default=0, help="... and its index in that seed's stream")
    src.add_argument("--shape", default=None, choices=["box", "l_shape", "t_shape", "pentagon", "star"],
                     help="... and its object kind (t_shape, pentagon and star are out of the training distribution)")
    parser.add_argument("--model", default=None,
                        help="flow, direct, plan, direct_plan, rigid, rigid_pose or flow_bw (shipped checkpoints), or a checkpoint path "
                             "(default: rigid_pose; the paper's F_flow: plan on the 70 x 70 planning grid, flow in the "
                             "paper's 140 x 140 configuration; flow and direct cost ~4x per step: a GPU's models)")
    parser.add_argument("--max-pushes", type=int, default=2, choices=[1, 2], help="push phases at most")
    parser.add_argument("--no-collision", action="store_true", help="ablation: without H_coll")
    parser.add_argument("--no-contact", action="store_true", help="ablation: without H_PoC")
    add_plan_choice_arguments(parser)
    add_prefer_fewer_argument(parser)
    add_judge_argument(parser)
    add_outer_iterations_argument(parser)
    parser.add_argument("--device", default="cpu", help="torch device of the problem (cpu, cuda)")
    add_jacobian_argument(parser)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-check", action="store_true", help="plan only, do not execute in Newton")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the plan, its check and the scene here")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd",
                        help="record the scene, the optimiser, the planned and the simulated motion")
    parser.add_argument("--png", default=None, metavar="FILE.png", help="draw the result")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def add_plan_choice_arguments(parser: argparse.ArgumentParser) -> None:
    """``--select`` and ``--shoot`` (the push commands); resolved by :func:`plan_choice`."""
    parser.add_argument("--select", default=None, choices=["violation", "rollout"],
                        help="when no restart is feasible: the least violating plan (violation: the paper's rule) or "
                             f"the one the model's own open-loop execution puts furthest into the goal "
                             f"(default: {DEFAULT_SELECT})")
    parser.add_argument("--shoot", type=int, default=None, metavar="N",
                        help="with --select rollout: N Adam steps of single shooting through the model on the "
                             "restarts it expects to do best (planning.push.shoot_push); 0: off (default: "
                             f"{DEFAULT_SHOOT} with --select rollout, 0 with violation)")


def add_jacobian_argument(parser: argparse.ArgumentParser) -> None:
    """``--jacobian`` (plan push, bench plan): :attr:`~warp_sdf.planning.push.PushConfig.jacobian`."""
    from warp_sdf.planning.problem import JACOBIAN_MODES

    parser.add_argument("--jacobian", default=None, choices=list(JACOBIAN_MODES),
                        help="how the solver takes its Jacobians: one backward pass per residual group (groups), one "
                             "forward and one backward pass for all groups (replicated), or auto: replicated on CUDA, "
                             "groups on the CPU (default: auto; the same Jacobian either way)")
    add_cuda_graph_argument(parser)


def add_cuda_graph_argument(parser: argparse.ArgumentParser) -> None:
    """``--cuda-graph [solver|shoot|all]`` (plan push, bench plan, eval push-plan): :func:`cuda_graph_parts`."""
    parser.add_argument("--cuda-graph", nargs="?", const="all", default=None, choices=list(CUDA_GRAPH_PARTS),
                        help="on CUDA, replay steps as CUDA graphs instead of launching them eagerly: the solver's "
                             "inner step (solver), the shooting step (shoot: verified with F_rigid only; with F_flow "
                             "it broke the CUDA context on 2026-12-24), or both (all, the value without one)")


#: ``--cuda-graph``'s values: which of the planner's steps are replayed as CUDA graphs (shooting, solver)
CUDA_GRAPH_PARTS = {"solver": (False, True), "shoot": (True, False), "all": (True, True)}


def cuda_graph_parts(args) -> tuple:
    """``(shooting graphed, solver graphed)`` from ``--cuda-graph`` (both False without the flag)."""
    value = getattr(args, "cuda_graph", None)
    return CUDA_GRAPH_PARTS[value] if value else (False, False)


def add_outer_iterations_argument(parser: argparse.ArgumentParser) -> None:
    """``--outer-iterations`` (plan push, eval push-plan); checked by :func:`outer_iterations`."""
    parser.add_argument("--outer-iterations", type=int, default=None, metavar="N",
                        help="the main solver's multiplier updates at most (problem (2) of every node; default: "
                             "the planner's 8): more for a model whose H_F the solver leaves unconverged")


def outer_iterations(args) -> int | None:
    """``--outer-iterations`` checked (None without the flag: the planner's own)."""
    n = getattr(args, "outer_iterations", None)
    if n is None:
        return None
    if int(n) < 1:
        raise UsageError(f"--outer-iterations must be at least 1, got {n}")
    return int(n)


def add_judge_argument(parser: argparse.ArgumentParser) -> None:
    """``--judge`` (plan push, eval push-plan); loaded by :func:`load_judge`."""
    parser.add_argument("--judge", default=None, metavar="MODEL",
                        help="with --select rollout: a second dynamics model (shipped name or checkpoint) that also "
                             "executes every candidate; the plan must reach the goal in both (the lower coverage "
                             "ranks; default: none; measured from rows only, docs/results.md)")


def judge_name(args, select: str) -> str | None:
    """``--judge`` checked (None without the flag): refused without the rollout choice."""
    name = getattr(args, "judge", None) or None
    if name and select != "rollout":
        raise UsageError("--judge ranks the models' executions of the candidates: it goes with --select rollout")
    return name


def load_judge(args, select: str, device: str = "cpu"):
    """The ``--judge`` model (:func:`judge_name`; None without the flag)."""
    name = judge_name(args, select)
    return None if name is None else load_model(name, device)


def add_prefer_fewer_argument(parser: argparse.ArgumentParser) -> None:
    """``--prefer-fewer`` (plan push, eval push-plan); checked by :func:`prefer_fewer`."""
    parser.add_argument("--prefer-fewer", type=float, default=0.0, metavar="C",
                        help="with --select rollout: take the plan with the fewest push phases whose execution by "
                             "the model covers at least C of the goal (0 < C <= 1; default 0: off; measured on a "
                             "subset only, docs/results.md)")


def config_from_args(args, dynamics):
    from warp_sdf.planning.pipeline import config_for

    select, shoot = plan_choice(args)
    shoot_graph, solver_graph = cuda_graph_parts(args)
    return config_for(dynamics, max_push_phases=int(args.max_pushes), use_collision=not args.no_collision,
                      use_contact=not args.no_contact, select=select, shoot_iterations=shoot,
                      prefer_fewer=prefer_fewer(args, select), jacobian=getattr(args, "jacobian", None) or "auto",
                      cuda_graph=shoot_graph, solver_graph=solver_graph,
                      outer_iterations=outer_iterations(args))


def prefer_fewer(args, select: str) -> float:
    """``--prefer-fewer`` checked: a coverage in [0, 1], and only with the rollout choice."""
    c = float(getattr(args, "prefer_fewer", 0.0) or 0.0)
    if not 0.0 <= c <= 1.0:
        raise UsageError(f"--prefer-fewer is a goal coverage in [0, 1], got {c}")
    if c and select != "rollout":
        raise UsageError("--prefer-fewer chooses among the model's executions: it goes with --select rollout")
    return c


def plan_choice(args) -> tuple[str, int]:
    """``(select, shoot iterations)`` of ``--select`` / ``--shoot`` with their defaults (:data:`DEFAULT_SELECT`;
    :data:`DEFAULT_SHOOT` with the rollout choice, 0 with the paper's rule); ``--shoot N`` > 0 with
    ``--select violation`` is refused."""
    select = getattr(args, "select", None) or DEFAULT_SELECT
    n = getattr(args, "shoot", None)
    if n is None:
        return select, (DEFAULT_SHOOT if select == "rollout" else 0)
    n = int(n)
    if n < 0:
        raise UsageError("--shoot must be >= 0")
    if n and select != "rollout":
        raise UsageError("--shoot improves the restarts the model's execution ranks: it goes with --select rollout")
    return select, n


def write_outputs(args, outcome, record, application_id: str) -> None:
    """``--json``: the outcome's JSON (strict, NaN as null); ``--rerun``: ``record(rec, outcome)`` into a new .rrd."""
    if args.json:
        from warp_sdf.sim.storage import json_safe

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(json_safe(outcome.to_json()), indent=1, allow_nan=False))
        print(f"wrote {args.json}", file=sys.stderr)
    if args.rerun:
        from warp_sdf import viz

        rec = viz.new_recording(args.rerun, application_id=application_id)
        record(rec, outcome)
        print(f"wrote {args.rerun}", file=sys.stderr)


def run(args) -> int:
    import torch

    from warp_sdf.planning.pipeline import plan_and_check, plot_outcome, record_outcome

    if args.threads:
        torch.set_num_threads(int(args.threads))
    scene = scene_from_args(args)
    dyn = load_model(args.model, args.device)
    judge = load_judge(args, plan_choice(args)[0], args.device)
    where = args.scene or f"seed {args.seed}, index {args.index}"
    obst = f", {len(scene.obstacles)} obstacle(s)" if scene.obstacles else ""
    print(f"plan push: {scene.shape_spec.get('kind')} object, pusher radius {scene.pusher_radius:.3f} m, goal at "
          f"{np.round(scene.goal.center, 3).tolist()}{obst} ({where}); model: {dyn.describe()}"
          + (f"; judge: {judge.describe()}" if judge is not None else ""), file=sys.stderr)
    outcome = plan_and_check(scene, dyn, config_from_args(args, dyn), check=not args.no_check, device=args.device,
                             progress=ProgressPrinter(enabled=not args.quiet), model=dyn.describe(), judge=judge)
    print_outcome(outcome)
    write_outputs(args, outcome, record_outcome, "warp_sdf_plan_push")
    if args.png:
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        plot_outcome(outcome, args.png)
        print(f"wrote {args.png}", file=sys.stderr)
    return 0
