"""Plan a push, execute it in Newton, record it: what ``warp-sdf plan push``, ``warp-sdf demo``
and ``warp-sdf eval push-plan`` share.

:func:`plan_and_check` runs :func:`~warp_sdf.planning.search.plan_push` with the config
the model asks for (:func:`config_for`), then executes the planned pusher trajectory
open loop in Newton (:func:`warp_sdf.sim.check.check_push_plan`); the verdict of the
whole is the exact goal coverage of the footprint at the simulated final pose.
:func:`record_outcome` writes the scene, the optimiser's iterations, the planned and the
simulated motion to a rerun recording; :func:`plot_outcome` draws them in a PNG.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from warp_sdf.planning.push import PushConfig
from warp_sdf.planning.scenes import PushScene
from warp_sdf.planning.search import PushPlan, plan_push

__all__ = ["PushOutcome", "config_for", "plan_and_check", "record_outcome", "plot_outcome", "IterationLog"]


def config_for(dynamics, base: PushConfig | None = None, outer_iterations: int | None = None,
               **overrides) -> PushConfig:
    """The planner's config for ``dynamics``: ``base`` (default :class:`PushConfig`) with H_F's
    tolerance from the model (its ``tolerance`` attribute, see
    :class:`~warp_sdf.planning.models.LearnedPushDynamics`) and, for a learned model, no
    tightened refinement (its floor is above a tightened tolerance; the open-loop rollout
    check guards against drift instead); ``overrides`` last. ``outer_iterations`` (None: the
    base's) sets the main solver's (``solver``, problem (2) of every node)."""
    cfg = base or PushConfig()
    tol = getattr(dynamics, "tolerance", None)
    if tol is not None:
        cfg = dataclasses.replace(cfg, dynamics_tol=float(tol), refine_factor=1.0)
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    if outer_iterations is not None:
        cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, outer_iterations=int(outer_iterations)))
    return cfg


@dataclass
class IterationLog:
    """The optimiser's progress, one row per solver step (from the ``progress`` callback)."""

    rows: list = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)

    def __call__(self, info: dict) -> None:
        row = {k: v for k, v in info.items() if k != "pusher_xy"}
        row["seconds"] = time.perf_counter() - self.t0
        if "pusher_xy" in info:
            row["pusher_xy"] = np.asarray(info["pusher_xy"], dtype=np.float64)
        self.rows.append(row)


@dataclass
class PushOutcome:
    """A planned and executed push.

    Attributes:
        scene: the scene.
        plan: the :class:`~warp_sdf.planning.search.PushPlan`.
        check: the Newton execution (:class:`warp_sdf.sim.check.PushCheckResult`), or None
            when not executed.
        plan_seconds, check_seconds: wall times.
        iterations: the optimiser's progress rows (:class:`IterationLog`).
        model: a description of the model.
    """

    scene: PushScene
    plan: PushPlan
    check: object = None
    plan_seconds: float = 0.0
    check_seconds: float = 0.0
    iterations: list = field(default_factory=list)
    model: str = ""

    @property
    def coverage(self) -> float:
        """Goal coverage of the footprint at the simulated final pose (NaN if not executed)."""
        return float(self.check.coverage) if self.check is not None else math.nan

    def to_json(self) -> dict:
        out = {"scene": self.scene.to_dict(), "model": self.model, "verdict": self.plan.verdict,
               "coverage": None if self.check is None else self.coverage,
               "simulated_final_pose": None if self.check is None else self.check.final_pose.tolist(),
               "plan_seconds": self.plan_seconds, "check_seconds": self.check_seconds,
               "plan": self.plan.to_plan_file(self.scene)}
        return out


def plan_and_check(scene: PushScene, dynamics, config: PushConfig | None = None, *, check: bool = True,
                   device: str = "cpu", progress: Optional[Callable[[dict], None]] = None,
                   model: str = "", judge=None) -> PushOutcome:
    """Plan ``scene`` with ``dynamics`` and execute the plan open loop in Newton.

    Args:
        scene: a validated :class:`PushScene`.
        dynamics: the planner's model (:class:`~warp_sdf.planning.problem.Dynamics`).
        config: the planner's config; None: :func:`config_for` the model.
        check: execute in Newton (False: plan only).
        device: torch device of the problem.
        progress: also called with every solver step's dict.
        model: a description for the JSON.
        judge: a second trained model for the rollout check and choice (:func:`plan_push`).
    Returns:
        :class:`PushOutcome`. An unsolvable scene gives a plan with verdict ``"infeasible"``
        (still executed, so its coverage is measured), never an exception.
    """
    cfg = config if config is not None else config_for(dynamics)
    log = IterationLog()

    def cb(info):
        log(info)
        if progress is not None:
            progress(info)

    t0 = time.perf_counter()
    plan = plan_push(scene, dynamics, cfg, device=device, progress=cb, judge=judge)
    t1 = time.perf_counter()
    result = None
    if check:
        from warp_sdf.sim import check as sim_check

        result = sim_check.check_push_plan(scene.check_dict(), plan.pusher_xy, pusher_xy0=scene.pusher_xy0,
                                           dt=plan.dt)
    return PushOutcome(scene=scene, plan=plan, check=result, plan_seconds=t1 - t0,
                       check_seconds=time.perf_counter() - t1, iterations=log.rows, model=model)


def record_outcome(rec, outcome: PushOutcome, grid=None) -> None:
    """Log a planned and executed push: the scene (object, pusher, goal), the optimiser's
    iterations (violation and cost per step, the best pusher path at each outer iteration),
    the planned motion (``plan/``) and the simulated one (``simulated/``)."""
    import rerun as rr

    from warp_sdf import viz

    scene, plan = outcome.scene, outcome.plan
    grid = grid or PushConfig().grid()
    import warp_sdf as ws

    sdf_o = scene.shape.sdf(grid).detach().cpu().numpy()
    sdf_p = ws.sdf_sphere(grid, radius=scene.pusher_radius).detach().cpu().numpy()
    # the optimiser: one row per solver step, on its own timeline
    for i, row in enumerate(outcome.iterations):
        rec.set_time("solver_step", sequence=i)
        for key in ("best_violation", "best_cost", "active"):
            if key in row and row[key] is not None:
                rec.log(f"optimiser/{key}", rr.Scalars(float(row[key])))
        if "pusher_xy" in row:
            rec.log("optimiser/pusher_path", rr.LineStrips3D(
                [np.c_[row["pusher_xy"], np.full(len(row["pusher_xy"]), scene.pusher_radius)]],
                colors=[(240, 200, 40)]))
    if scene.obstacles:
        rec.log("scene/obstacles", rr.LineStrips3D(
            [np.c_[np.vstack([o.polygon(), o.polygon()[:1]]), np.full(5, o.height)] for o in scene.obstacles],
            colors=[(120, 120, 120)]), static=True)
    pusher_plan = np.vstack([scene.pusher_xy0, plan.pusher_xy])
    viz.record_push_episode(rec, "plan", {"object_pose": plan.object_poses, "pusher_xy": pusher_plan,
                                          "sdf_object": sdf_o, "sdf_pusher": sdf_p}, grid=grid,
                            object_mesh=scene.shape.mesh(), pusher_radius=scene.pusher_radius,
                            goal_polygon=scene.goal.polygon, image_every=4)
    if outcome.check is not None:
        c = outcome.check
        poses = np.asarray(c.poses)
        viz.record_push_episode(rec, "simulated", {"object_pose": poses, "pusher_xy": pusher_plan[-len(poses):],
                                                   "contact": np.asarray(c.contact)}, grid=grid,
                                object_mesh=scene.shape.mesh(), pusher_radius=scene.pusher_radius,
                                goal_polygon=scene.goal.polygon,
                                extra_scalars={"coverage": np.asarray(c.coverage_per_step)})


def plot_outcome(outcome: PushOutcome, path) -> None:
    """A PNG of the push: goal, object at the start, planned and simulated final footprints,
    the pusher's path; the title gives the verdict and the coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scene, plan = outcome.scene, outcome.plan
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    g = np.asarray(scene.goal.polygon)
    ax.fill(g[:, 0], g[:, 1], color=(0.75, 0.92, 0.75), label="goal")
    for k, ob in enumerate(scene.obstacles):
        o = ob.polygon()
        ax.fill(o[:, 0], o[:, 1], color="0.55", label="obstacle" if k == 0 else None)

    def outline(poly, **kw):
        p = np.vstack([poly, poly[:1]])
        ax.plot(p[:, 0], p[:, 1], **kw)

    outline(scene.footprint_at(scene.object_pose0), color="0.4", lw=1.5, label="object, start")
    outline(scene.footprint_at(plan.predicted_final_pose), color="tab:blue", ls="--", lw=1.5,
            label="planned (model)")
    if outcome.check is not None:
        outline(scene.footprint_at(outcome.check.final_pose), color="tab:red", lw=2, label="simulated (Newton)")
    path_xy = np.vstack([scene.pusher_xy0, plan.pusher_xy])
    ax.plot(path_xy[:, 0], path_xy[:, 1], ".-", color="goldenrod", lw=1, ms=3, label="pusher path")
    ax.add_patch(plt.Circle(scene.pusher_xy0, scene.pusher_radius, color="goldenrod", alpha=0.5))
    t = scene.table_half_extent
    ax.set_xlim(-t, t)
    ax.set_ylim(-t, t)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    cov = "not executed" if outcome.check is None else f"coverage {100 * outcome.coverage:.1f} %"
    ax.set_title(f"{plan.verdict}, {len(plan.phases) // 2} push phase(s), {cov}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
