"""Planning pushes with the learned SDF dynamics (paper sec. 4 problem (2), sec. 7.2.3).

Formulation (all poses are offsets from the observed scene, ``q_0 = 0``):

* Phases: a phase sequence is a tuple of ``"free"`` and ``"push"`` phases; this planner
  uses ``(free, push)`` (one push) and ``(free, push, free, push)`` (two pushes). The
  leading free phase takes the pusher from where it was observed to the object, the
  middle one around it to the second push's side. ``free_steps`` steps per free phase,
  ``push_steps`` per push phase, control step ``dt`` = 0.1 s (the data's). Defaults:
  6 + 10 steps for one push (N = 16, 1.6 s), 32 for two: a push of the data has 10
  moving steps. In free phases the object keeps
  its pose (it is at rest while nothing pushes it; ``hold_object_in_free``).
* Constraints: H_F (the learned model, :func:`~warp_sdf.planning.problem.h_dynamics`) at
  every step; H_coll (object vs pusher) at every step, and between steps (both bodies
  interpolated, ``swept_fractions``) in free phases where the pusher moves fast; H_PoC
  (contact) at every step of a push phase; H_g (object inside the goal) at the last
  step; the pusher's step length at most ``push_step_max`` per step in push phases (the
  data pushes at 21 mm per step: 0.21 m/s at dt = 0.1 s) and ``free_step_max`` in free
  phases.
* Cost: the pusher's motion only, ``sum_t |p_t - p_{t-1}|^2 / motion_scale^2``.
* Restarts: the paper's 4 fixed pusher starts around the object per push phase (the
  same 4 in every scene: at ``start_distance`` from the object's centre towards +x, +y,
  -x, -y, moving with the object's initial guess, which goes straight to the goal
  centre over the push phases). 4 problems for one push phase, 16 for two; each node of
  the phase search solves all its problems as one batch (:mod:`warp_sdf.planning.search`).
* Per node (:func:`solve_push_node`): a homotopy's cheap first stage places the pusher
  along the object's initial path with the analytic terms only (no network); then
  problem (2); the feasible restarts are refined with a tighter H_F tolerance, and
  executed open loop in the model (:func:`rollout_push`): a restart is a solution only
  if that execution ends in the goal. The result is the problem with the least
  violation (feasible ones by cost).

Tolerances (the solver's "violation <= 1"): H_F's RMS difference ``dynamics_tol`` [m];
H_coll an inequality, at most its value with the pusher pressed ``coll_depth`` into a
flat side of the object (measured on the scene's own SDFs) plus ``coll_tol`` of that, so
that it does not fight H_PoC's contact; H_PoC ``poc_tol`` (default 0.8 grid spacings:
the hard minimum over nodes cannot resolve less); H_g ``goal_tol`` of the object's area;
step lengths ``step_tol`` over their limits.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

import warp_sdf as ws
from warp_sdf.errors import UsageError
from warp_sdf.planning.problem import (
    VALIDATE_POSES,
    Body,
    Dynamics,
    TrajectoryProblem,
    anchor_term,
    check_jacobian_mode,
    collision_term,
    fit_se2,
    contact_term,
    dynamics_term,
    goal_term,
    motion_cost_term,
    step_length_term,
    swept_collision_term,
)
from warp_sdf.planning.scenes import PushScene
from warp_sdf.planning.solver import SolverConfig, rank_problems

__all__ = ["PushConfig", "PushProblemSpec", "NodeResult", "build_push_problem", "solve_push_node", "push_phases",
           "rollout_push", "execute_in_model", "choice_coverage", "START_DIRECTIONS"]

#: The paper's 4 fixed pusher starts around the object: directions from its centre [rad].
START_DIRECTIONS = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)


@dataclass
class PushConfig:
    """Settings of the pushing planner (units m, s, rad).

    Attributes:
        grid_lo, grid_hi, grid_shape: the task grid X_h (the dataset's by default).
        dt: control step [s] (the data's 0.1 s).
        free_steps, push_steps: steps per free / push phase.
        push_step_max, free_step_max: the pusher's largest step in push / free phases [m].
        start_distance: distance of the 4 pusher starts from the object's centre [m] (with
            ``init_contact`` off).
        init_contact: each push phase's pusher guess touches the object's side facing its
            start direction (the support distance of the footprint along it plus the pusher
            radius, less ``coll_depth``), moving with the object's guess: a push from behind
            when the direction is opposite to the motion. Off: ``start_distance`` away, which
            leaves the homotopy's first stage to find contact anywhere on the outline (often a
            side the pusher then slides along).
        sharpness: sigmoid slope of H_coll and H_g [1/m]; None: 4 / spacing.
        dynamics_tol: tolerance of H_F as an RMS SDF difference [m]. It bounds how far the
            planned object may stray from the model's prediction at each step (about
            1.4x this in position), which accumulates over a trajectory; it must still lie
            above the model's own floor, the RMS of its predictions around their best rigid
            fit (:func:`rollout_push` reports it).
        coll_depth: H_coll <= its value with the pusher this deep in a flat side (the bound) [m].
        coll_tol: tolerance on that inequality, as a fraction of the bound.
        poc_tol: H_PoC tolerance [m]; None: 0.8 grid spacings.
        goal_tol: H_g tolerance as a fraction of the object's area.
        goal_margin: the goal region is shrunk by this much for planning [m].
        step_tol: tolerance on the step-length inequality [m].
        motion_scale: the pusher's motion cost is ``sum |dp|^2 / motion_scale^2``.
        swept_fractions: where between steps the free-phase collision is also checked.
        use_collision, use_contact: the ablation of paper sec. D switches these off.
        prune: per push count, the solver's pruning schedule for that node
            (``((after_outer_iteration, keep), ...)``); the default keeps 4 of the 16
            two-push problems after the first outer iteration and 2 after the third.
        refine_factor, refine_solver: the feasible restarts of a node are re-solved with H_F's
            tolerance times ``refine_factor`` (kept where they stay feasible): within its
            tolerance the planned object can drift towards the goal at every step, which
            open-loop execution lacks. ``refine_factor=1`` skips it.
        rollout_check, rollout_min_coverage: each feasible restart is executed open loop in the
            model (:func:`rollout_push`); it counts as a solution only if that leaves at least
            ``rollout_min_coverage`` of the footprint in the goal (exact polygon coverage).
        hold_object_in_free: the object keeps its pose through free phases (it is at rest
            while nothing pushes it); H_F still holds there, so it is the pusher that must
            not disturb it. False: the object's free-phase poses are variables too.
        max_push_phases: 1 or 2.
        solver: the :class:`SolverConfig` of every node. By default a problem stops as soon
            as it is feasible and a node as soon as one of its problems is
            (``enough_feasible=1``): the first feasible plan is taken, to save network
            evaluations; ``enough_feasible=0`` solves every restart to the end and picks
            the cheapest feasible one, as the paper does.
        init_object: the object's initial guess: ``"straight"`` to the goal centre over the
            push phases (still in free phases), or ``"static"`` (H_g has no gradient while the
            object is wholly outside the goal, so "static" needs a goal that overlaps it).
        init_pusher: ``"follow"`` (each push phase's pusher moves with the object's guess at
            its start offset) or ``"static"`` (it waits at its start point).
        place_solver: the homotopy's first stage (pusher only, object held on its guess,
            analytic terms only); None skips it.
        init_rollout: after that stage, the object's guess is replaced by the model's own
            open-loop execution of the placed pusher path (:func:`rollout_push`), so that problem
            (2) starts where H_F holds (up to the model's floor) and the solver has to move the
            pusher, not to reconcile an object path the model would not produce. For a learned
            model whose predictions are not exact this is what makes H_F's tolerance reachable.
            Only for the restarts whose execution ends at least ``init_rollout_min_coverage`` in
            the goal (H_g has no gradient while the object is wholly outside it).
        prefix_solver, prefix_keep: the prefix check of an unsolved node (see
            :class:`NodeResult`); None skips it (then such a node is expanded only if a
            restart of its goal problem was feasible without the goal).
        select: which plan is returned when no restart of any node is feasible: ``"violation"``
            (the paper's rule: the least violating restart) or ``"rollout"`` (every restart is
            executed open loop in the model, :func:`rollout_push`, and the one whose execution
            covers the goal best is taken, among those whose constraints other than H_F and
            H_g are within ``select_slack`` of their tolerances; ties by violation). Within
            H_F's tolerance the planned object can drift from where the model would move it at
            every step (measured: 4-9 cm over a plan), so the least violating plan need not be
            the one the model itself expects to work; with a model whose open-loop execution
            tracks the simulator, the rollout is the better judge.
        select_slack: that bound on the other constraints, in units of their tolerances.
        prefer_fewer: with ``select="rollout"``: when > 0, the rollout choice is made in the node
            with the fewest push phases whose best candidate's execution by the model covers at
            least this much of the goal (over all nodes as before when none does). Off (0) by
            default: measured on the two-push scenes of the Fig. 3 boxes
            (``scripts/push_selection_study.py``), one push executed by the model at >= 95 %
            beats the two-push plan in Newton more often than not (docs/results.md), not yet
            evaluated on whole evaluations.
        shoot_iterations, shoot_keep: with ``select="rollout"`` and iterations > 0, the
            ``shoot_keep`` restarts of a node whose model execution covers the goal best are
            improved by :func:`shoot_push` (single shooting through the model) and kept where
            their execution then covers more of the goal, unless the restart was a solution and
            its shot plan is not (:func:`shot_lost_solution`; ``shoot_keeps_solutions=False`` is the
            rule before 2026-12-24, which kept the shot path on any rise of coverage, for replanning rows
            made with it); 0: off.
        jacobian: how every stage's solver takes its Jacobians
            (:meth:`~warp_sdf.planning.problem.TrajectoryProblem.solve`): ``"groups"`` (one
            backward pass per residual group), ``"replicated"`` (one forward and one backward
            pass for all groups) or ``"auto"`` (replicated on a CUDA device, groups on the CPU).
            The same Jacobian either way.
        cuda_graph: on a CUDA device, :func:`shoot_push` captures its step (the model's open-loop execution
            and its backward pass, a chain of some thousands of small launches) once per call as a CUDA graph
            and replays it (on an H200, F_rigid: 160 ms eager, 22 ms replayed, the same gradient to 1e-5,
            ``scripts/cuda_graph_probe.py``). **Off by default** (opt-in: ``--cuda-graph``): with F_flow at
            140 x 140 on an H200 (20 planner processes, 2026-12-24) the replay check failed (gradient 1.3e-3 off
            the eager step) and every process's CUDA context then died of an illegal memory access, in the
            replays or in the eager steps after the fallback; verified only for F_rigid on one process. Since
            2026-12-25 the ops' caches neither take nor drop entries during a capture and the graph keeps their
            tensors for its life (a hazard found by reading; not the cause of that failure, which came in the first
            scene, where no cache fills: ``tools/perf/cache_churn.py``), and the replay check allows the spread of
            two eager steps (the second taken, and printed, only where the check fails). No effect on the CPU. Since
            2026-12-25 the graph is captured into the pool the solver's graphs share, without emptying the cache per
            call (``solver.release_graph_memory`` gives that memory back).
        solver_graph: on a CUDA device, every stage's solver captures its inner step (the trial evaluation of all
            the node's restarts, their Jacobian and the update, thousands of small launches) once per solve as a
            CUDA graph and replays it (:func:`~warp_sdf.planning.solver.solve`'s ``cuda_graph``: the iterates of the
            eager solver, which evaluates only the active restarts, to float32 rounding; a graph lives for one
            batch of one solve and keeps the ops' cached tensors it read). On an H100 a warm scene of 20 problems
            plans 2.9x faster with both graphs (docs/benchmarks.md, G6). Off by default (opt-in: ``--cuda-graph``
            sets it with ``cuda_graph``; ``--cuda-graph solver`` alone). No effect on the CPU.
        dtype: dtype of the SDFs and ops (float32).
    """

    grid_lo: tuple = (-0.35, -0.35)
    grid_hi: tuple = (0.35, 0.35)
    grid_shape: tuple = (140, 140)
    dt: float = 0.1
    free_steps: int = 6
    push_steps: int = 10
    push_step_max: float = 0.024
    free_step_max: float = 0.04
    start_distance: float = 0.12
    init_contact: bool = True
    sharpness: Optional[float] = None
    dynamics_tol: float = 5e-4
    coll_depth: float = 1e-3
    coll_tol: float = 0.25
    poc_tol: Optional[float] = None
    goal_tol: float = 0.02
    goal_margin: float = 0.0
    step_tol: float = 1e-3
    motion_scale: float = 0.05
    swept_fractions: tuple = (0.25, 0.5, 0.75)
    use_collision: bool = True
    use_contact: bool = True
    max_push_phases: int = 2
    init_object: str = "straight"
    init_pusher: str = "follow"
    place_solver: Optional[SolverConfig] = field(default_factory=lambda: SolverConfig(
        outer_iterations=4, inner_iterations=15, violation_tol=1.0, stop_when_feasible=True, max_step=1.5))
    prefix_solver: Optional[SolverConfig] = field(default_factory=lambda: SolverConfig(
        outer_iterations=3, inner_iterations=10, violation_tol=1.0, stop_when_feasible=True, max_step=1.5))
    prefix_keep: int = 2
    hold_object_in_free: bool = True
    init_rollout: bool = False
    init_rollout_min_coverage: float = 0.1
    prune: dict = field(default_factory=lambda: {1: (), 2: ((1, 4), (3, 2))})
    refine_factor: float = 0.5
    rollout_check: bool = True
    rollout_min_coverage: float = 0.95
    refine_solver: Optional[SolverConfig] = field(default_factory=lambda: SolverConfig(
        outer_iterations=3, inner_iterations=8, violation_tol=1.0, stop_when_feasible=True, max_step=1.0))
    solver: SolverConfig = field(default_factory=lambda: SolverConfig(
        outer_iterations=8, inner_iterations=12, violation_tol=1.0, stop_when_feasible=True, cost_rtol=1e-3,
        max_step=1.5, mu0=1.0, mu_growth=4.0, violation_shrink=0.5, prune=(), enough_feasible=1))
    select: str = "violation"
    select_slack: float = 2.0
    prefer_fewer: float = 0.0
    shoot_iterations: int = 0
    shoot_keep: int = 4
    shoot_keeps_solutions: bool = True
    jacobian: str = "auto"
    cuda_graph: bool = False
    solver_graph: bool = False
    dtype: torch.dtype = torch.float32

    def __post_init__(self):
        if self.select not in ("violation", "rollout"):
            raise ValueError(f"select must be 'violation' or 'rollout', got {self.select!r}")
        check_jacobian_mode(self.jacobian)
        if not 0.0 <= self.prefer_fewer <= 1.0:
            raise ValueError(f"prefer_fewer is a goal coverage in [0, 1], got {self.prefer_fewer}")

    def grid(self) -> ws.Grid:
        return ws.Grid(self.grid_lo, self.grid_hi, self.grid_shape)

    def to_json(self) -> dict:
        d = asdict(self)
        d["dtype"] = str(self.dtype).replace("torch.", "")
        return d


def push_phases(push_count: int) -> tuple:
    """The phase sequence with ``push_count`` push phases: ``(free, push) * push_count``."""
    return ("free", "push") * int(push_count)


@dataclass
class PushProblemSpec:
    """A built pushing problem: the batched problem, its layout and the scene quantities.

    Attributes:
        problem: the :class:`TrajectoryProblem` (B = 4 ** pushes restarts).
        phases: the phase sequence.
        phase_of_step: ``(N + 1,)`` phase index of each step (step 0: -1).
        starts: ``(B, pushes)`` start-direction index of each restart's push phases.
        x0: ``(B, D)`` initial guesses.
        tolerances: term name -> the largest physical value within tolerance (H_F RMS [m],
            H_coll [m^2], H_PoC [m], H_g [m^2], step length [m]).
        offsets: term name -> what to add to the term's raw value to get the physical one
            (inequalities are written as value - bound).
        object_area: footprint area [m^2].
    """

    problem: TrajectoryProblem
    phases: tuple
    phase_of_step: np.ndarray
    starts: np.ndarray
    x0: torch.Tensor
    tolerances: dict
    offsets: dict
    object_area: float


def _contact_scale(scene: PushScene, grid, obj_sdf, pusher_sdf, depth, sharpness, dtype, device):
    """H_coll of the pusher pressed ``depth`` into the middle of the object's longest side (body frame)."""
    foot = np.asarray(scene.shape.footprint, dtype=np.float64)
    a, b = foot, np.roll(foot, -1, axis=0)
    k = int(np.argmax(np.linalg.norm(b - a, axis=1)))
    e = b[k] - a[k]
    n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for a counter-clockwise polygon
    c = 0.5 * (a[k] + b[k]) + n * (scene.pusher_radius - depth)
    q2 = torch.tensor([c[0], c[1], 0.0], dtype=dtype, device=device)
    return float(ws.collision(obj_sdf, pusher_sdf, grid, sharpness=sharpness, q2=q2))


def _polar_path(center, p_from, p_to, count, r_min):
    """(count, 2) points from p_from to p_to going around ``center`` (angle and radius
    interpolated, the shorter way round, radius at least r_min); the last point is p_to."""
    a0 = math.atan2(p_from[1] - center[1], p_from[0] - center[0])
    a1 = math.atan2(p_to[1] - center[1], p_to[0] - center[0])
    da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    r0 = float(np.linalg.norm(p_from - center))
    r1 = float(np.linalg.norm(p_to - center))
    s = np.arange(1, count + 1) / count
    r = np.maximum(r0 + (r1 - r0) * s, r_min)
    r[-1] = r1
    ang = a0 + da * s
    return center + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


def obstacle_sdf(obstacles, grid: ws.Grid) -> torch.Tensor:
    """The union of box obstacles as a world-frame 2D SDF on ``grid`` [m] (exact box distances)."""
    from warp_sdf.sim.geometry import box_signed_distance

    pts = grid.points(dtype=torch.float64).reshape(-1, 2).numpy()
    d = np.min([box_signed_distance(o.center, o.half_extents, o.yaw, pts) for o in obstacles], axis=0)
    return torch.from_numpy(d.reshape(tuple(grid.shape)))


def build_push_problem(scene: PushScene, dynamics: Dynamics, push_count: int, config: PushConfig | None = None,
                       device: str = "cpu", stage: str = "full") -> PushProblemSpec:
    """The batched problem of the phase sequence with ``push_count`` push phases and its 4 ** push_count restarts.

    ``stage="full"`` is problem (2). ``stage="place"`` is the cheap first stage of the
    homotopy in :func:`solve_push_node`: no learned term, the object held on its initial
    guess (``anchor``), so only the pusher moves, to satisfy contact, collision and
    step lengths along the object's initial path (no network evaluations).
    ``stage="prefix"`` is problem (2) without the goal: the node's continuous problem as a
    prefix of longer phase sequences, whose feasibility decides whether it is expanded."""
    if stage not in ("full", "place", "prefix"):
        raise ValueError(f"stage must be 'full', 'place' or 'prefix', got {stage!r}")
    cfg = config or PushConfig()
    if push_count not in (1, 2):
        raise UsageError(f"push_count must be 1 or 2, got {push_count}")
    grid = cfg.grid()
    dtype = cfg.dtype
    phases = push_phases(push_count)
    lengths = [cfg.free_steps if p == "free" else cfg.push_steps for p in phases]
    N = int(sum(lengths))
    phase_of_step = np.full(N + 1, -1)
    bounds = np.cumsum([0] + lengths)
    for k in range(len(phases)):
        phase_of_step[bounds[k] + 1: bounds[k + 1] + 1] = k
    steps_all = tuple(range(1, N + 1))
    steps_push = tuple(t for t in steps_all if phases[phase_of_step[t]] == "push")
    steps_free = tuple(t for t in steps_all if phases[phase_of_step[t]] == "free")

    obj_sdf = scene.shape.sdf(grid).to(device=device, dtype=dtype)
    pusher_sdf = ws.sdf_sphere(grid, radius=scene.pusher_radius).to(device=device, dtype=dtype)
    goal_sdf = scene.goal.sdf(grid).to(device=device, dtype=dtype) + float(cfg.goal_margin)
    a = cfg.sharpness if cfg.sharpness is not None else 4.0 / min(grid.spacing)
    coll_bound = _contact_scale(scene, grid, obj_sdf, pusher_sdf, cfg.coll_depth, a, dtype, device)
    poc_tol = cfg.poc_tol if cfg.poc_tol is not None else 0.8 * min(grid.spacing)
    area = float(scene.shape.area)
    goal_tol = cfg.goal_tol * area

    # the object is at rest in free phases (nothing pushes it; quasi-static): it keeps its pose
    obj = Body("object", obj_sdf, torch.tensor(scene.object_pose0, dtype=dtype), (True, True, True),
               (0.01, 0.01, 0.05), hold=steps_free if cfg.hold_object_in_free else ())
    pusher = Body("pusher", pusher_sdf, torch.tensor([*scene.pusher_xy0, 0.0], dtype=dtype), (True, True, False),
                  (0.01, 0.01, 0.1))
    terms = [dynamics_term(dynamics, "object", "pusher", steps_all, scale=cfg.dynamics_tol)] if stage != "place" else []
    if cfg.use_collision:
        # an inequality: below the bound (the pusher pressed coll_depth into a flat side) the
        # overlap integral is not pushed further down, so it does not fight H_PoC's contact
        terms.append(collision_term("object", "pusher", steps_all, scale=cfg.coll_tol * coll_bound, sharpness=a,
                                    kind="ineq", bound=coll_bound, name="coll"))
        if steps_free and cfg.swept_fractions:
            terms.append(swept_collision_term("object", "pusher", steps_free, scale=cfg.coll_tol * coll_bound,
                                              sharpness=a, fractions=cfg.swept_fractions, kind="ineq",
                                              bound=coll_bound, name="coll_swept"))
    if cfg.use_contact:
        terms.append(contact_term("object", "pusher", steps_push, scale=poc_tol, name="poc"))
    if stage == "full":
        terms.append(goal_term("object", goal_sdf, (N,), scale=goal_tol, sharpness=a, name="goal"))
    terms.append(step_length_term("pusher", steps_push, max_length=cfg.push_step_max, scale=cfg.step_tol,
                                  name="step_push"))
    if steps_free:
        terms.append(step_length_term("pusher", steps_free, max_length=cfg.free_step_max, scale=cfg.step_tol,
                                      name="step_free"))
    terms.append(motion_cost_term("pusher", steps_all, scale=cfg.motion_scale, name="motion"))
    bodies = [obj, pusher]
    if scene.obstacles:
        # one static body, the union of the boxes; object and pusher stay out of it at every
        # step, the pusher also between steps (its free-phase steps are up to 4 cm)
        bodies.append(Body("obstacles", obstacle_sdf(scene.obstacles, grid).to(device=device, dtype=dtype),
                           torch.zeros(3, dtype=dtype), (False, False, False)))
        for who in ("object", "pusher"):
            terms.append(collision_term(who, "obstacles", steps_all, scale=coll_bound, sharpness=a, kind="ineq",
                                        name=f"obst_{who}"))
        terms.append(swept_collision_term("pusher", "obstacles", steps_all, scale=coll_bound, sharpness=a,
                                          fractions=cfg.swept_fractions or (0.5,), kind="ineq",
                                          name="obst_pusher_swept"))

    starts = np.array(np.meshgrid(*[range(4)] * push_count, indexing="ij")).reshape(push_count, -1).T  # (B, K)
    B = len(starts)

    # initial guesses: the object straight to the goal centre over the push phases (split evenly),
    # still in free phases; the pusher at the start point of each push phase, moving with the object
    x0_obj = np.asarray(scene.object_pose0[:2], dtype=np.float64)
    goal_c = np.asarray(scene.goal.center, dtype=np.float64)
    push_idx = [k for k, p in enumerate(phases) if p == "push"]
    obj_xy = np.zeros((N + 1, 2))
    obj_xy[0] = x0_obj
    for t in range(1, N + 1):
        k = phase_of_step[t]
        if phases[k] == "push":
            j = push_idx.index(k)
            s = (t - bounds[k]) / lengths[k]
            obj_xy[t] = x0_obj + (goal_c - x0_obj) * (j + s) / push_count
        else:
            obj_xy[t] = obj_xy[t - 1]
    r_clear = float(scene.shape.radius) + scene.pusher_radius + 0.01
    foot_world = scene.footprint_at([0.0, 0.0, scene.object_pose0[2]])  # body axes at the observed yaw
    pusher_xy = np.zeros((B, N + 1, 2))
    for b in range(B):
        pusher_xy[b, 0] = scene.pusher_xy0
        for k, p in enumerate(phases):
            t0, t1 = bounds[k] + 1, bounds[k + 1]
            if p == "push":
                ang = START_DIRECTIONS[starts[b, push_idx.index(k)]]
                u = np.array([math.cos(ang), math.sin(ang)])
                dist = cfg.start_distance
                if cfg.init_contact:
                    # touching the object's side that faces this direction, pressed coll_depth in
                    dist = float((foot_world @ u).max()) + scene.pusher_radius - cfg.coll_depth
                pusher_xy[b, t0:t1 + 1] = obj_xy[t0:t1 + 1] + dist * u
        for k, p in enumerate(phases):
            t0, t1 = bounds[k] + 1, bounds[k + 1]
            if p == "free":
                nxt = pusher_xy[b, t1 + 1] if t1 + 1 <= N else pusher_xy[b, t0 - 1]
                pusher_xy[b, t0:t1 + 1] = _polar_path(obj_xy[t0 - 1], pusher_xy[b, t0 - 1], nxt, t1 - t0 + 1, r_clear)
    if cfg.init_pusher == "static":  # each push phase's pusher at its start point, still
        for b in range(B):
            for k, p in enumerate(phases):
                t0, t1 = bounds[k] + 1, bounds[k + 1]
                if p == "push":
                    pusher_xy[b, t0:t1 + 1] = pusher_xy[b, t0]
    off_obj = np.zeros((B, N, 3))
    if cfg.init_object == "straight":
        off_obj[:, :, :2] = (obj_xy[1:] - x0_obj)[None]
    off_push = np.zeros((B, N, 3))
    off_push[:, :, :2] = pusher_xy[:, 1:] - np.asarray(scene.pusher_xy0)[None, None]
    if stage == "place":
        target = torch.zeros(B, N + 1, 3, dtype=dtype, device=device)
        target[:, :, :2] = torch.from_numpy(np.concatenate([np.zeros((B, 1, 2)), off_obj[:, :, :2]], 1)
                                            + np.asarray(scene.object_pose0[:2])).to(dtype)
        target[:, :, 2] = float(scene.object_pose0[2])
        terms.append(anchor_term("object", target, steps_all, scale=cfg.step_tol, name="anchor"))
    problem = TrajectoryProblem(grid, bodies, N, terms, B, dtype=dtype)
    if hasattr(dynamics, "samples"):
        problem.counted.append(dynamics)  # its network evaluations, also those of a CUDA graph's replays
    x0 = problem.pack({"object": torch.from_numpy(off_obj), "pusher": torch.from_numpy(off_push)})
    coll_tol = (1 + cfg.coll_tol) * coll_bound
    tolerances = {"dynamics": cfg.dynamics_tol, "coll": coll_tol, "coll_swept": coll_tol, "poc": poc_tol,
                  "goal": goal_tol, "step_push": cfg.push_step_max + cfg.step_tol,
                  "step_free": cfg.free_step_max + cfg.step_tol, "anchor": cfg.step_tol,
                  "obst_object": coll_bound, "obst_pusher": coll_bound, "obst_pusher_swept": coll_bound}
    offsets = {"coll": coll_bound, "coll_swept": coll_bound, "step_push": cfg.push_step_max,
               "step_free": cfg.free_step_max}
    names = {t.name for t in terms}
    return PushProblemSpec(problem, phases, phase_of_step, starts, x0,
                           {k: v for k, v in tolerances.items() if k in names},
                           {k: v for k, v in offsets.items() if k in names}, area)


@dataclass
class NodeResult:
    """The solved problems of one node of the phase search (one phase sequence, all restarts).

    Attributes:
        phases: the phase sequence.
        best: index of the best restart (least violation, then cost).
        feasible: whether the best restart satisfies every constraint (the node solves the task).
        prefix_feasible: some restart satisfies every constraint except the goal (the node may be
            expanded); when no restart of the goal problem does, the ``prefix_keep`` closest ones
            are re-solved without the goal (``prefix_solver``) to decide.
        violation, cost: ``(B,)`` normalised max violation and cost per restart.
        violation_no_goal: ``(B,)`` the max violation without the goal term.
        term_max: per term, ``(B,)`` max of |value| / tolerance (ineq: max(value, 0) / tolerance).
        pusher_xy: ``(B, N + 1, 2)`` world pusher centres (row 0: the observed start) [m].
        object_pose: ``(B, N + 1, 3)`` planned (predicted) object poses [m, rad].
        values: per term, ``(B, S, C)`` physical values at the solution (see ``tolerances``).
        tolerances: per term, the largest physical value within tolerance.
        refined: ``(B,)`` the restarts that also satisfy the tightened H_F tolerance.
        rollout_pose: ``(B, N + 1, 3)`` object poses of the model's open-loop execution of
            each feasible restart (with ``select="rollout"`` of every restart) and of the best one
            (NaN for the others).
        rollout_coverage: ``(B,)`` goal coverage at the end of that execution (NaN: not run).
        violation_other: ``(B,)`` the max violation of the terms other than H_F and H_g (for a shot
            restart: of the solution that seeded it), the filter of ``select="rollout"``.
        shot: ``(B,)`` restarts whose pusher path :func:`shoot_push` replaced; their object poses
            are then the model's execution of it, and violation, cost and values are problem (2)'s
            terms evaluated at that plan.
        judge_coverage: ``(B,)`` with a judge (a second trained model): the goal coverage of the
            judge's open-loop execution of each restart the model executed (NaN: not run); the
            rollout choice and the rollout check then use the lower of the two
            (:func:`choice_coverage`).
        seconds: wall time of the node's solve; iterations: ``(B,)`` solver steps.
        timing: the problem's time split (learned / analytic term forward passes).
        restarts: ``(B, pushes)`` start direction indices.
    """

    phases: tuple
    best: int
    feasible: bool
    prefix_feasible: bool
    violation: np.ndarray
    cost: np.ndarray
    violation_no_goal: np.ndarray
    term_max: dict
    pusher_xy: np.ndarray
    object_pose: np.ndarray
    values: dict
    seconds: float
    iterations: np.ndarray
    timing: dict
    restarts: np.ndarray
    pruned: np.ndarray
    tolerances: dict
    refined: np.ndarray = None
    rollout_pose: np.ndarray = None
    rollout_coverage: np.ndarray = None
    violation_other: np.ndarray = None
    shot: np.ndarray = None
    judge_coverage: np.ndarray = None


def choice_coverage(coverage, judge=None) -> np.ndarray:
    """``(B,)`` the coverage the rollout choice ranks: the model's execution's (``coverage``), or with a
    judge's (``judge``, not None) the lower of the two; NaN where the model did not execute the restart,
    a judge's NaN counts as 0. Lists with None (rows read back from JSON) are NaN."""
    cov = np.asarray(coverage, dtype=np.float64)
    if judge is None:
        return cov
    return np.where(np.isfinite(cov), np.minimum(cov, np.nan_to_num(np.asarray(judge, np.float64), nan=0.0)), np.nan)


def rollout_push(problem: TrajectoryProblem, dynamics: Dynamics, pusher_poses: torch.Tensor,
                 iterations: int = 4) -> tuple:
    """The model executed open loop along planned pusher paths, with a rigid pose fitted to
    each of its predictions (:func:`~warp_sdf.planning.problem.fit_se2`).

    Step by step: ``F[T(o_{t-1})phi_obj, T(p_{t-1})phi_pusher, T(p_t)phi_pusher]`` on the
    model's grid, then ``o_t`` = the pose whose rendering fits that prediction best. So
    the prediction never feeds the model (each step sees a clean rigid SDF, as in training),
    and the object's poses are the model's, not the planner's: the planned object poses may
    differ within H_F's tolerance at every step, which adds up over a trajectory.

    Args:
        problem: the node's problem (bodies ``object`` and ``pusher``).
        dynamics: the model.
        pusher_poses: ``(k, N + 1, 3)`` world pusher poses (row 0 the start).
        iterations: Gauss-Newton steps of each fit.
    Returns:
        ``(object poses (k, N + 1, 3), fit RMS (k, N) [m])``.
    """
    mgrid = getattr(dynamics, "grid", None) or problem.grid
    phi_o = problem.sdf_on("object", mgrid)
    phi_p = problem.sdf_on("pusher", mgrid)
    k, n1 = pusher_poses.shape[:2]
    q = problem.body("object").pose0.to(phi_o.dtype).expand(k, 3).clone()
    out = [q]
    rms = []
    with torch.no_grad():
        pushers = ws.transform(phi_p, mgrid, pusher_poses.to(phi_p.dtype), validate=VALIDATE_POSES)
        for t in range(1, n1):
            pred = dynamics(ws.transform(phi_o, mgrid, q, validate=VALIDATE_POSES), pushers[:, t - 1], pushers[:, t])
            q, r = fit_se2(phi_o, mgrid, pred, q, iterations)
            out.append(q)
            rms.append(r)
    return torch.stack(out, 1), torch.stack(rms, 1)


def execute_in_model(problem: TrajectoryProblem, dynamics: Dynamics, scene: PushScene,
                     pusher_poses: torch.Tensor) -> tuple:
    """:func:`rollout_push` of ``pusher_poses`` ``(k, N + 1, 3)`` and the goal coverage where each ends:
    ``(object poses (k, N + 1, 3) float64 numpy, coverage (k,))``."""
    qo, _ = rollout_push(problem, dynamics, pusher_poses)
    qo = qo.double().cpu().numpy()
    return qo, np.array([scene.coverage(q[-1]) for q in qo], dtype=np.float64)


def shoot_push(problem: TrajectoryProblem, dynamics: Dynamics, scene: PushScene, pusher_poses: torch.Tensor,
               phase_of_step: np.ndarray, phases: tuple, config: "PushConfig", iterations: int = 30,
               lr: float = 2e-3) -> torch.Tensor:
    """Single shooting in SDF space: the pusher paths improved through the model's own open-loop execution.

    ``phi_t = F[phi_{t-1}, T(p_{t-1})phi_pusher, T(p_t)phi_pusher]`` from the observed object, every
    step differentiable (the model and the transform kernel), and Adam on the pusher's positions
    ``p_1..p_N`` (``p_0`` is the observed start) against: H_g of the last predicted SDF (the part of
    the object outside the goal, over its area), H_coll of each predicted object and the pusher above
    its bound (:func:`build_push_problem`'s), and the step-length limits of push and free phases.
    Unlike problem (2), no object pose is a variable, so no tolerance lets the planned object drift
    from the model's prediction: what is optimised is what the model predicts the path does.

    Args:
        problem: the node's problem (its bodies' SDFs and grid).
        dynamics: the model (any SDF model; its predictions feed it back).
        scene: the scene (goal, object area).
        pusher_poses: ``(k, N + 1, 3)`` world pusher poses to start from (row 0: the start).
        phase_of_step, phases: the node's layout (step limits per phase).
        config: the planner's config (limits, sharpness).
        iterations, lr: Adam steps and step size [m].
    Returns:
        ``(k, N + 1, 3)`` improved pusher poses (no gradient).
    """
    mgrid = getattr(dynamics, "grid", None) or problem.grid
    dtype = torch.float32
    phi_o = problem.sdf_on("object", mgrid).to(dtype)
    phi_p = problem.sdf_on("pusher", mgrid).to(dtype)
    goal_sdf = scene.goal.sdf(mgrid).to(device=phi_o.device, dtype=dtype) + float(config.goal_margin)
    a = config.sharpness if config.sharpness is not None else 4.0 / min(mgrid.spacing)
    k, n1 = pusher_poses.shape[:2]
    q0 = problem.body("object").pose0.to(device=phi_o.device, dtype=dtype)
    start = ws.transform(phi_o, mgrid, q0[None].expand(k, 3).contiguous())
    area = float(scene.shape.area)
    # H_coll's bound: the pusher pressed coll_depth into a flat side, on this grid
    bound = float(_contact_scale(scene, mgrid, phi_o, phi_p, config.coll_depth, a, dtype, phi_o.device))
    limits = torch.tensor([config.free_step_max if phases[phase_of_step[t]] == "free" else config.push_step_max
                           for t in range(1, n1)], dtype=dtype, device=phi_o.device)
    p0 = pusher_poses[:, :1, :2].to(dtype).detach()
    off = (pusher_poses[:, 1:, :2].to(dtype) - p0).detach().clone().requires_grad_(True)

    def loss_of(off):
        path = torch.cat([p0, p0 + off], 1)
        q = torch.cat([path, torch.zeros_like(path[..., :1])], -1)
        pushers = ws.transform(phi_p, mgrid, q.contiguous(), validate=VALIDATE_POSES)
        phi, phis = start, []
        for t in range(1, n1):
            phi = dynamics(phi, pushers[:, t - 1], pushers[:, t])
            phis.append(phi)
        # H_coll of every predicted object and its pusher in one call (one launch each way, not one a step)
        coll = (torch.relu(ws.collision(torch.stack(phis, 1), pushers[:, 1:], mgrid, sharpness=a) - bound) / bound).sum(1)
        goal = ws.goal(phi, goal_sdf, mgrid, sharpness=a) / area
        steps = (path[:, 1:] - path[:, :-1]).norm(dim=-1)
        over = torch.relu(steps - limits) / config.step_tol
        return goal / config.goal_tol + coll + over.square().sum(1)

    step = _graphed_step(loss_of, off) if (config.cuda_graph and iterations > 0) else None
    opt = torch.optim.Adam([off], lr=lr)
    best, best_loss = off.detach().clone(), torch.full((k,), float("inf"), device=off.device)
    for it in range(int(iterations) + 1):
        if step is not None:
            loss = step()  # the replay: the loss at ``off`` and its gradient in ``off.grad``
        else:
            loss = loss_of(off)
        with torch.no_grad():  # no boolean indexing: it would wait for the device at every step
            better = loss.detach() < best_loss
            best = torch.where(better[:, None, None], off.detach(), best)
            best_loss = torch.where(better, loss.detach(), best_loss)
        if it == iterations:
            break
        if step is None:
            opt.zero_grad()
            loss.sum().backward()
        opt.step()
    if step is not None and hasattr(dynamics, "samples"):
        dynamics.samples += (int(iterations) + 1) * k * (n1 - 1)  # the replays' network evaluations
    out = pusher_poses.detach().clone()
    out[:, 1:, :2] = (p0 + best).to(out.dtype)
    if step is not None:
        # the graph's memory (its static tensors: the loss, ``off.grad``, the activations; GBs at 140 x 140) stays in
        # the graphs' shared pool, which the next capture (a solver's, a shooting's) takes from; emptying the cache
        # here cost 155 ms a call on an H100 (2026-12-25). solver.release_graph_memory gives it back.
        del step, loss
        off.grad = None
    return out


#: the words of the warning :func:`shoot_push` gives where its step's CUDA graph could not be used (bench plan counts them)
GRAPH_FALLBACK = "CUDA graph capture failed"


def _graphed_step(loss_of, off: torch.Tensor):
    """``loss_of(off)`` and its backward pass into ``off.grad``, captured as one CUDA graph: returns a function that
    replays it and gives the loss (a static tensor, rewritten by every replay; ``off.grad`` likewise, so it must not
    be zeroed or set to None between replays). One eager step on a side stream first (lazy initialisation, compiled
    kernels), as torch's capture recipe asks; Warp's launches go on torch's current stream and are captured with
    the torch kernels, into the graphs' shared pool (:func:`~warp_sdf.planning.solver._capture_into`). The first
    replay is checked against the eager step's loss and gradient at the same point (gradient within 1e-3 relative,
    or within 4 times the spread of a second eager step, taken only where the first check fails). Where the capture
    fails or that check does, a warning and None (the caller steps eagerly). None, without a warning, off a CUDA
    device (a CPU steps eagerly)."""
    import warnings

    if not off.is_cuda:
        return None

    from warp_sdf import _inputs

    from warp_sdf.planning.solver import _capture_into, _on_side_stream

    prev = torch.cuda.current_stream(off.device)

    def eager_grad():
        off.grad = None
        loss = loss_of(off)
        loss.sum().backward()
        return loss.detach(), off.grad.detach().clone()

    def captured():
        loss = loss_of(off)
        loss.sum().backward()
        return loss

    try:
        eager_loss, eager_grad_ = _on_side_stream(eager_grad, off.device)  # the warm-up, and the replay's check
        off.grad = None
        graph = torch.cuda.CUDAGraph()
        static_loss = _capture_into(graph, captured)  # the graphs' shared pool: no device sync, no cache emptying
        # the ops' cached tensors the capture read, kept while the graph lives (no cache eviction can free them)
        pinned = _inputs.cached_tensors()
        graph.replay()  # at the warm-up's point: the replay must give its loss and gradient
        err = float((off.grad - eager_grad_).norm() / eager_grad_.norm().clamp_min(1e-30))
        close = torch.allclose(static_loss.detach(), eager_loss, rtol=1e-4, atol=1e-6)
        if not (close and err <= 1e-3):
            # two eager steps at one point differ where the backward adds in a varying order (atomics): the replay
            # may differ from the eager step by that much again (a second eager step only where the first check fails)
            static_grad = off.grad  # the graph's own buffer (its replays write it)
            _, again = _on_side_stream(eager_grad, off.device)
            spread = float((again - eager_grad_).norm() / eager_grad_.norm().clamp_min(1e-30))
            off.grad = static_grad  # the graph's own gradient buffer holds the replay's
            if not (close and err <= max(1e-3, 4 * spread)):
                raise RuntimeError(f"the replay differs from the eager step (gradient {err:.1e} relative; two eager "
                                   f"steps {spread:.1e})")
    except Exception as e:  # e.g. an op that synchronises: eager steps are still right
        torch.cuda.set_stream(prev)  # a capture that fails in its end leaves its stream current
        off.grad = None
        warnings.warn(f"shoot_push: {GRAPH_FALLBACK} ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                      "stepping eagerly", RuntimeWarning, stacklevel=3)
        return None

    def step():
        graph.replay()
        return static_loss

    step.pinned = pinned  # see above
    return step


def _rollout_guess(problem: TrajectoryProblem, dynamics: Dynamics, x: torch.Tensor, scene: PushScene,
                   min_coverage: float) -> torch.Tensor:
    """``x`` with the object's offsets replaced by the model's open-loop execution of its pusher
    path, for the restarts whose execution ends at least ``min_coverage`` in the goal (elsewhere H_g
    would have no gradient: the object's guess keeps its straight path to the goal there)."""
    with torch.no_grad():
        off = problem.offsets(x)
        poses = problem.poses(x)
        qo, _ = rollout_push(problem, dynamics, poses["pusher"])
        end = qo[:, -1].double().cpu().numpy()
        keep = torch.tensor([scene.coverage(e) >= min_coverage for e in end], device=qo.device)
        pose0 = problem.body("object").pose0.to(qo.dtype)
        new = (qo[:, 1:] - pose0).to(off["object"].dtype)
        off["object"] = torch.where(keep[:, None, None], new, off["object"])
        return problem.pack(off)


def _timing(runs) -> dict:
    """Where a node's time went: per stage (place / main / prefix) the solver's split
    (forward, backward, solver work) and the forward split between the learned term
    (rendering + network) and the analytic ones; totals over the stages."""
    out = {"stages": {}}
    tot = {"forward_s": 0.0, "backward_s": 0.0, "solver_s": 0.0, "step_s": 0.0, "learned_forward_s": 0.0,
           "analytic_forward_s": 0.0, "evaluations": 0, "backward_passes": 0, "seconds": 0.0}
    for name, res, prob in runs:
        st = dict(res.timing)
        st.update(learned_forward_s=prob.timing["learned_s"], analytic_forward_s=prob.timing["analytic_s"],
                  evaluations=int(res.evaluations), backward_passes=int(res.backward_passes), seconds=res.seconds)
        out["stages"][name] = st
        for k in tot:
            tot[k] += st.get(k, 0)
    out.update(tot)
    return out


def shot_lost_solution(shot: np.ndarray, seed_violation: np.ndarray, seed_coverage: np.ndarray,
                       shot_violation: np.ndarray, shot_coverage: np.ndarray, tol: float,
                       min_coverage: float) -> np.ndarray:
    """``(B,)`` the shot restarts that were solutions before shooting (violation within ``tol``, the checked
    coverage at least ``min_coverage``) and are not after it (their shot plan's terms, evaluated with the
    model's execution as the object's path, above ``tol``, or its checked coverage short): these keep their
    seed. The coverages are what the rollout check reads (:func:`choice_coverage`: the model's, or the lower
    of the model's and a judge's). Shooting raises the model's coverage, but a plan that meets every
    constraint of problem (2) is not traded for one that does not (before 2026-12-24 it was, on any rise of
    coverage, e.g. 0.9998 to 1.0, and the node then reported the shot plan's collision as infeasible)."""
    def ok(violation, coverage):
        return (np.asarray(violation) <= tol) & (np.nan_to_num(np.asarray(coverage), nan=-1.0) >= min_coverage)

    return np.asarray(shot, dtype=bool) & ok(seed_violation, seed_coverage) & ~ok(shot_violation, shot_coverage)


def solve_push_node(scene: PushScene, dynamics: Dynamics, push_count: int, config: PushConfig | None = None,
                    device: str = "cpu", progress: Optional[Callable[[dict], None]] = None,
                    judge: Dynamics | None = None) -> NodeResult:
    """Build and solve (one batch) the problems of the node with ``push_count`` push phases.

    ``judge``: a second trained model that also executes every restart the model executed (after
    shooting); the rollout check and choice then use the lower of the two coverages, so a plan is
    taken only where both models put the object in the goal (``NodeResult.judge_coverage``). The
    optimisation and the shooting use ``dynamics`` alone."""
    cfg = config or PushConfig()
    t0 = time.perf_counter()
    timings = []
    spec = build_push_problem(scene, dynamics, push_count, cfg, device)
    x0 = spec.x0
    if cfg.place_solver is not None:
        place = build_push_problem(scene, dynamics, push_count, cfg, device, stage="place")
        pl = place.problem.solve(place.x0, cfg.place_solver, jacobian=cfg.jacobian, cuda_graph=cfg.solver_graph)
        x0 = pl.x
        timings.append(("place", pl, place.problem))
    if cfg.init_rollout:
        x0 = _rollout_guess(spec.problem, dynamics, x0, scene, cfg.init_rollout_min_coverage)
    solver_cfg = cfg.solver
    if cfg.prune.get(push_count):
        solver_cfg = dataclasses.replace(solver_cfg, prune=tuple(cfg.prune[push_count]))
    def with_path(info):
        # the best active problem's pusher path, for the progress display and recordings
        if "x_best" in info:
            with torch.no_grad():
                path = spec.problem.poses(info["x_best"][None].to(x0.dtype))["pusher"][0, :, :2]
            info = {**info, "pusher_xy": path.double().cpu().numpy()}
        progress(info)

    res = spec.problem.solve(x0, solver_cfg, progress=None if progress is None else with_path, jacobian=cfg.jacobian,
                             cuda_graph=cfg.solver_graph)
    timings.append(("main", res, spec.problem))
    x = res.x.clone()
    tol = cfg.solver.violation_tol
    refined = np.zeros(len(x), dtype=bool)
    if cfg.refine_factor < 1.0 and cfg.refine_solver is not None and bool(res.feasible.any()):
        # The feasible restarts again, with H_F's tolerance tightened: within its tolerance the
        # object may drift towards the goal at every step where the model would not move it,
        # which the open-loop execution then lacks. Kept where still feasible.
        tight = dataclasses.replace(cfg, dynamics_tol=cfg.dynamics_tol * cfg.refine_factor)
        ref = build_push_problem(scene, dynamics, push_count, tight, device)
        rows = res.feasible.nonzero().squeeze(1)
        rr = ref.problem.solve(x[rows], cfg.refine_solver, jacobian=cfg.jacobian, cuda_graph=cfg.solver_graph)
        timings.append(("refine", rr, ref.problem))
        ok = rr.feasible
        x[rows[ok]] = rr.x[ok]
        refined[rows[ok].cpu().numpy()] = True
    def evaluate(x):
        with torch.no_grad():
            values = {k: v.detach().double() for k, v in spec.problem.values(x).items()}
            poses = spec.problem.poses(x)
        term_max = {}
        cost_t = torch.zeros(len(x), dtype=torch.float64)
        for term in spec.problem.terms:
            v = values[term.name] / term.scale
            if term.kind == "cost":
                cost_t += v.square().flatten(1).sum(1).cpu()
                continue
            v = v.abs() if term.kind == "eq" else v.clamp_min(0)
            term_max[term.name] = v.flatten(1).amax(1).cpu().numpy()
        violation = np.max(np.stack(list(term_max.values())), axis=0)
        no_goal = np.max(np.stack([v for k, v in term_max.items() if k != "goal"]), axis=0)
        # the terms other than H_F and H_g: the filter of select="rollout"
        other = np.max(np.stack([v for k, v in term_max.items() if k not in ("goal", "dynamics")]), axis=0)
        return values, poses, term_max, violation, no_goal, other, cost_t

    values, poses, term_max, violation, no_goal, other, cost_t = evaluate(x)
    B = len(x)
    rollout_pose = np.full((B, spec.problem.step_count + 1, 3), np.nan)
    rollout_cov = np.full(B, np.nan)
    shot = np.zeros(B, dtype=bool)
    pusher_out = poses["pusher"]
    timing_shoot = 0.0
    shot_kept_seed = 0
    judge_cov = None
    if cfg.rollout_check:
        # the feasible restarts executed open loop in the model: their coverage of the goal
        t1 = time.perf_counter()
        rows = np.nonzero(violation <= tol)[0] if cfg.select != "rollout" else np.arange(len(violation))
        if len(rows):
            rollout_pose[rows], rollout_cov[rows] = execute_in_model(spec.problem, dynamics, scene,
                                                                     poses["pusher"][torch.as_tensor(rows)])
        if cfg.select == "rollout" and cfg.shoot_iterations > 0:
            # the restarts the model expects to do best, improved by shooting through the model
            ok = np.nonzero(other <= cfg.select_slack)[0]
            rows = ok[np.argsort(-np.nan_to_num(rollout_cov[ok], nan=-1.0), kind="stable")][:cfg.shoot_keep]
            if len(rows):
                t_shoot = time.perf_counter()
                idx = torch.as_tensor(rows)
                shot_p = shoot_push(spec.problem, dynamics, scene, pusher_out[idx], spec.phase_of_step, spec.phases,
                                    cfg, iterations=cfg.shoot_iterations)
                qo, cov = execute_in_model(spec.problem, dynamics, scene, shot_p)
                seed_pusher = pusher_out
                pusher_out = pusher_out.clone()
                seed_cov, seed_pose = rollout_cov.copy(), rollout_pose.copy()
                for j, r in enumerate(rows):
                    c = cov[j]
                    if c > rollout_cov[r]:
                        rollout_cov[r], rollout_pose[r] = c, qo[j]
                        pusher_out[r] = shot_p[j].to(pusher_out.dtype)
                        shot[r] = True
                timing_shoot = time.perf_counter() - t_shoot
            if shot.any():
                # a shot restart's plan is its new pusher path with the model's execution as the object's
                # path: problem (2)'s terms evaluated there, so its constraints and verdict are its own
                x_seed, seeded, seed_violation = x, other, violation
                obj_w = poses["object"].detach().clone()
                obj_w[torch.as_tensor(np.nonzero(shot)[0])] = torch.as_tensor(
                    rollout_pose[shot], dtype=obj_w.dtype, device=obj_w.device)
                p0o, p0p = spec.problem.body("object").pose0, spec.problem.body("pusher").pose0
                x = spec.problem.pack({"object": (obj_w[:, 1:] - p0o.to(obj_w)).double(),
                                       "pusher": (pusher_out[:, 1:] - p0p.to(pusher_out)).double()}).to(x.dtype)
                values, poses, term_max, violation, no_goal, other, cost_t = evaluate(x)
                # a restart that was a solution already (feasible, its execution in the goal) keeps its seed
                # where the shot path would not be one (its plan's terms above their tolerances)
                seed_check, shot_check = seed_cov, rollout_cov
                if judge is not None and cfg.shoot_keeps_solutions:
                    # the check reads the judge's coverage too: it executes both paths of the shot restarts
                    rs = np.nonzero(shot)[0]
                    seed_j, shot_j = np.full(B, np.nan), np.full(B, np.nan)
                    seed_j[rs] = execute_in_model(spec.problem, judge, scene, seed_pusher[torch.as_tensor(rs)])[1]
                    shot_j[rs] = execute_in_model(spec.problem, judge, scene, pusher_out[torch.as_tensor(rs)])[1]
                    seed_check, shot_check = choice_coverage(seed_cov, seed_j), choice_coverage(rollout_cov, shot_j)
                lost = (shot_lost_solution(shot, seed_violation, seed_check, violation, shot_check, tol,
                                           cfg.rollout_min_coverage)
                        if cfg.shoot_keeps_solutions else np.zeros(B, dtype=bool))
                if lost.any():
                    back = torch.as_tensor(np.nonzero(lost)[0], device=x.device)
                    x = x.clone()
                    x[back] = x_seed[back]
                    rollout_cov[lost], rollout_pose[lost] = seed_cov[lost], seed_pose[lost]
                    shot &= ~lost
                    values, poses, term_max, violation, no_goal, other, cost_t = evaluate(x)
                shot_kept_seed = int(lost.sum())
                # the choice among restarts still filters a shot one by its seed's collision, contact and step
                # terms (the shooting objective keeps collision and step limits itself; contact along a
                # model execution is not required of it)
                other = np.where(shot, seeded, other)
                pusher_out = poses["pusher"]
        timing_rollout = time.perf_counter() - t1 - timing_shoot
        if judge is not None:
            t_j = time.perf_counter()
            judge_cov = np.full(B, np.nan)
            rows = np.nonzero(np.isfinite(rollout_cov))[0]
            if len(rows):
                judge_cov[rows] = execute_in_model(spec.problem, judge, scene, pusher_out[torch.as_tensor(rows)])[1]
            timing_judge = time.perf_counter() - t_j
        # a restart that the model's own open-loop execution (and the judge's, if any) leaves outside
        # the goal is not a solution (its planned object drifted within H_F's tolerance)
        checked = choice_coverage(rollout_cov, judge_cov)
        short = (violation <= tol) & ~(checked >= cfg.rollout_min_coverage)
        violation = np.where(short, np.maximum(violation, tol * (1 + 1e-6)), violation)
    else:
        timing_rollout = 0.0
        if judge is not None:
            raise ValueError("a judge needs the rollout check (config.rollout_check)")
    cost = cost_t.numpy()
    order = rank_problems(torch.from_numpy(violation), cost_t, tol)
    best = int(order[0])
    feasible = bool(violation[best] <= tol)
    if cfg.rollout_check and not np.isfinite(rollout_cov[best]):
        # the node's own plan where the check did not execute it (an infeasible best restart under the paper's
        # rule): executed in the model too, so that a plan always says where the model itself moves the object
        # (within H_F's tolerance the planned object drifts from there; the evaluation's breakdown). No choice
        # reads it: the paper's rule takes the least violating plan, and the rollout choice executed every restart
        t1 = time.perf_counter()
        rows = torch.as_tensor([best])
        rollout_pose[[best]], rollout_cov[[best]] = execute_in_model(spec.problem, dynamics, scene, pusher_out[rows])
        timing_rollout += time.perf_counter() - t1
    prefix_feasible = bool((no_goal <= tol).any())
    if not feasible and not prefix_feasible and cfg.prefix_solver is not None:
        # Is the node's continuous problem feasible as a prefix, i.e. without the goal? The
        # goal's pull may be what broke the other constraints: solve it without the goal for
        # the restarts that came closest, from the resting guess (object still, pusher
        # waiting at its start point), which only has to establish contact.
        rest = dataclasses.replace(cfg, init_object="static", init_pusher="static")
        pre = build_push_problem(scene, dynamics, push_count, rest, device, stage="prefix")
        pick = torch.as_tensor(np.argsort(no_goal, kind="stable")[:cfg.prefix_keep])
        xp = pre.x0[pick]
        if cfg.place_solver is not None:
            place = build_push_problem(scene, dynamics, push_count, rest, device, stage="place")
            xp = place.problem.solve(xp, cfg.place_solver, jacobian=cfg.jacobian, cuda_graph=cfg.solver_graph).x
        pres = pre.problem.solve(xp, cfg.prefix_solver, jacobian=cfg.jacobian, cuda_graph=cfg.solver_graph)
        timings.append(("prefix", pres, pre.problem))
        prefix_feasible = bool(pres.feasible.any())
        no_goal[pick.numpy()] = np.minimum(no_goal[pick.numpy()], pres.violation.cpu().numpy())
    timing = _timing(timings)
    timing["rollout_s"] = timing_rollout
    timing["shoot_s"] = timing_shoot
    timing["shot_kept_seed"] = shot_kept_seed
    if judge is not None:
        timing["judge_s"] = timing_judge
    return NodeResult(phases=spec.phases, best=best, feasible=feasible,
                      prefix_feasible=prefix_feasible, violation=violation, cost=cost,
                      violation_no_goal=no_goal, term_max=term_max,
                      pusher_xy=pusher_out[..., :2].double().cpu().numpy(),
                      object_pose=poses["object"].double().cpu().numpy(),
                      values={k: v.cpu().numpy() + spec.offsets.get(k, 0.0) for k, v in values.items()},
                      seconds=time.perf_counter() - t0,
                      iterations=res.iterations.cpu().numpy(), timing=timing,
                      restarts=spec.starts, pruned=res.pruned.cpu().numpy(), tolerances=dict(spec.tolerances),
                      refined=refined, rollout_pose=rollout_pose, rollout_coverage=rollout_cov,
                      violation_other=other, shot=shot, judge_coverage=judge_cov)
