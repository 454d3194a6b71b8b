"""Planning with signed-distance functionals (paper sec. 4, problem (2)).

* :mod:`warp_sdf.planning.solver`: the batched constrained solver (augmented Lagrangian
  with an inner Levenberg-Marquardt / structured-secant loop), B problems at once.
* :mod:`warp_sdf.planning.problem`: trajectory problems over posed SDFs: bodies, terms
  (analytic ``ws.collision`` / ``ws.goal`` / ``ws.contact`` fused with the poses, and the
  learned H_F through the :class:`~warp_sdf.planning.problem.Dynamics` protocol).
* :mod:`warp_sdf.planning.push`: the pushing task (phases, restarts, tolerances).
* :mod:`warp_sdf.planning.search`: the search over phase sequences and :func:`plan_push`.
* :mod:`warp_sdf.planning.scenes`: pushing scenes: files, validation, the evaluation generator.

Typical use::

    from warp_sdf import planning
    scene = planning.load_push_scene("scene.json")       # or planning.sample_push_scene(seed, i)
    plan = planning.plan_push(scene, dynamics)           # dynamics: a planning.Dynamics
    plan.verdict, plan.pusher_xy, plan.summary()
    json.dump(plan.to_plan_file(scene), open("plan.json", "w"))   # for `warp-sdf check push`
"""

from warp_sdf.planning.problem import Dynamics, fit_se2, h_dynamics
from warp_sdf.planning.push import PushConfig, rollout_push
from warp_sdf.planning.scenes import (
    PushScene,
    load_push_scene,
    sample_push_scene,
    sample_push_scenes,
    save_push_scene,
)
from warp_sdf.planning.search import PushPlan, plan_push
from warp_sdf.planning.solver import Evaluation, SolverConfig, SolveResult, Structure, solve

__all__ = [
    "Dynamics",
    "Evaluation",
    "PushConfig",
    "PushPlan",
    "PushScene",
    "SolveResult",
    "SolverConfig",
    "Structure",
    "fit_se2",
    "h_dynamics",
    "load_push_scene",
    "plan_push",
    "rollout_push",
    "sample_push_scene",
    "sample_push_scenes",
    "save_push_scene",
    "solve",
]
