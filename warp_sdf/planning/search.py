"""The search over phase sequences (the discrete part of problem (2)) and the pushing planner's entry point.

Nodes are phase sequences ``s_{1:K}``; the root's children are the one-push sequence
``(free, push)``; a node's child appends ``(free, push)``. Breadth first, level by level:
every node of a level is solved as one batch of its restarts
(:func:`~warp_sdf.planning.push.solve_push_node`); the search stops at the first level
with a node that solves the task (every constraint within tolerance, the goal
included), and otherwise expands only the nodes whose continuous problem is feasible
without the goal (some restart satisfies H_F, H_coll, H_PoC and the step limits: the
motion is realisable, only the goal is not reached yet). So the one-push problems
are solved before any two-push problem is built, and a scene that one push solves
never pays for the 16 two-push problems. The plan is the best restart (least
violation, then cost) over all solved nodes; if none solves the task, the least
violating restart over all nodes, with the verdict ``"infeasible"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from warp_sdf.planning.problem import Dynamics
from warp_sdf.planning.push import NodeResult, PushConfig, choice_coverage, solve_push_node
from warp_sdf.planning.scenes import PushScene

__all__ = ["PushPlan", "plan_push", "search_phases"]


@dataclass
class PushPlan:
    """A pushing plan and how it was found.

    Attributes:
        verdict: ``"solved"`` (every constraint within tolerance) or ``"infeasible"``.
        phases: the phase sequence of the plan.
        pusher_xy: ``(N, 2)`` pusher centre at the end of each control step [m] (the
            simulator's ``pusher_xy``; its start is the scene's ``pusher_xy0``).
        object_poses: ``(N + 1, 3)`` object poses the plan predicts [m, rad] (row 0 observed).
        predicted_final_pose: ``(3,)`` the last of them.
        rollout_final_pose: ``(3,)`` the object's final pose when the model executes the
            plan open loop (:func:`~warp_sdf.planning.push.rollout_push`; NaN if not run).
        rollout_coverage: the goal coverage at that pose (NaN if not run).
        judge_coverage: the judge's execution's coverage (NaN: no judge).
        violation: max normalised violation (1 = at tolerance) of the plan.
        cost: the plan's motion cost.
        constraints: per term, the max over steps of |value| / tolerance (ineq: of the excess).
        constraint_values: per term, the max raw value over steps (its unit: m, m^2).
        tolerances: per term, its tolerance (same unit).
        restart: the plan's start direction per push phase (indices of ``START_DIRECTIONS``).
        dt: control step [s].
        seconds: planning wall time.
        nodes: one summary per solved node.
    """

    verdict: str
    phases: tuple
    pusher_xy: np.ndarray
    object_poses: np.ndarray
    predicted_final_pose: np.ndarray
    rollout_final_pose: np.ndarray
    rollout_coverage: float
    violation: float
    cost: float
    constraints: dict
    constraint_values: dict
    tolerances: dict
    restart: list
    dt: float
    seconds: float
    nodes: list = field(default_factory=list)
    candidates: list = field(default_factory=list)
    """Per node of ``nodes``, every restart's ``"pusher_xy"`` ``(B, N, 2)`` (as ``pusher_xy``) and
    ``"rollout_final_pose"`` ``(B, 3)`` (NaN: not executed): what a study of another choice among them
    executes (not in :meth:`summary`)."""
    judge_coverage: float = float("nan")

    @property
    def solved(self) -> bool:
        return self.verdict == "solved"

    def summary(self) -> dict:
        """JSON-ready summary (no trajectories)."""
        return {"verdict": self.verdict, "phases": list(self.phases), "violation": self.violation, "cost": self.cost,
                "constraints": self.constraints, "constraint_values": self.constraint_values,
                "tolerances": self.tolerances, "restart": self.restart,
                "predicted_final_pose": self.predicted_final_pose.tolist(),
                "rollout_final_pose": self.rollout_final_pose.tolist(), "rollout_coverage": self.rollout_coverage,
                **({} if np.isnan(self.judge_coverage) else {"judge_coverage": self.judge_coverage}),
                "seconds": self.seconds,
                "steps": int(len(self.pusher_xy)), "dt": self.dt, "nodes": self.nodes}

    def to_plan_file(self, scene: PushScene) -> dict:
        """The plan file (docs/datasets.md "Plan files") for ``warp-sdf check push`` /
        :func:`warp_sdf.sim.check_push_plan`, with this plan's summary under ``"planner"``."""
        return {"task": "push", "shape": dict(scene.shape_spec), "pusher_radius": scene.pusher_radius,
                "object_pose0": scene.object_pose0.tolist(),
                "goal": {"center": [float(v) for v in scene.goal.center],
                         "half_extent": float(scene.goal.half_extent)},
                "pusher_xy0": scene.pusher_xy0.tolist(), "pusher_xy": self.pusher_xy.tolist(), "dt": self.dt,
                "planner": self.summary()}


def _node_summary(node: NodeResult) -> dict:
    return {"phases": list(node.phases), "restarts": int(len(node.violation)), "best": node.best,
            "feasible": node.feasible, "prefix_feasible": node.prefix_feasible,
            "violation": node.violation.tolist(), "violation_no_goal": node.violation_no_goal.tolist(),
            "cost": node.cost.tolist(), "iterations": node.iterations.tolist(), "pruned": node.pruned.tolist(),
            "refined": node.refined.tolist(), "rollout_coverage": [None if np.isnan(v) else float(v)
                                                                   for v in node.rollout_coverage],
            **({"violation_other": node.violation_other.tolist()} if node.violation_other is not None else {}),
            "seconds": node.seconds, "timing": node.timing,
            **({"shot": node.shot.tolist()} if node.shot is not None and node.shot.any() else {}),
            **({"judge_coverage": [None if np.isnan(v) else float(v) for v in node.judge_coverage]}
               if node.judge_coverage is not None else {})}


def search_phases(solve: Callable[[int], NodeResult], max_push_phases: int = 2) -> list:
    """Breadth-first search over the push count 1..max_push_phases (see the module docstring).

    Args:
        solve: solves the node with that many push phases (all its restarts in one batch).
        max_push_phases: depth limit.
    Returns:
        The solved nodes, in order.
    """
    nodes = []
    for pushes in range(1, int(max_push_phases) + 1):
        node = solve(pushes)
        nodes.append(node)
        if node.feasible or not node.prefix_feasible:
            break
    return nodes


COVERAGE_TIE = 1e-6
"""The rollout choice ranks goal coverages binned to multiples of this (then the least violation wins):
coverage is an area ratio, and two executions that both end fully inside the goal differ by rounding
(1 - 2e-16 against 1 - 6e-16), which must not decide between them."""


def rollout_key(coverage: float, violation: float) -> tuple:
    """The rollout choice's order (smaller is better): the model's goal coverage binned to
    :data:`COVERAGE_TIE` (an integer bin, so the key is exact), then the violation; a NaN coverage or
    violation ranks last."""
    c, v = float(coverage), float(violation)
    return (-int(np.round(c / COVERAGE_TIE)) if np.isfinite(c) else 1, v if np.isfinite(v) else np.inf)


def rollout_eligible(coverage, other, slack: float) -> np.ndarray:
    """The restarts the rollout choice may take: executed by the model (finite coverage) with the terms other
    than H_F and H_g within ``slack`` (``other`` None: none). Lists with None (rows read back from JSON) are NaN."""
    if other is None:
        return np.zeros(0, dtype=np.int64)
    c = np.asarray(coverage, dtype=np.float64)
    o = np.asarray(other, dtype=np.float64)
    return np.nonzero(np.isfinite(c) & (o <= slack))[0]


def _pick(nodes: list, select: str = "violation", slack: float = 2.0, prefer_fewer: float = 0.0) -> tuple:
    """(node, restart) of the plan: the best feasible restart by cost, else (``select="violation"``)
    the least violating one, or (``"rollout"``) the one whose open-loop execution in the model covers
    the goal best among those whose other constraints are within ``slack`` (coverages binned to
    :data:`COVERAGE_TIE`, ties by violation: :func:`rollout_key`; with a judge, the lower of the model's
    and the judge's coverage: :func:`~warp_sdf.planning.push.choice_coverage`); with
    ``prefer_fewer`` > 0, that choice is made in the first node (fewest pushes) whose best candidate
    covers at least ``prefer_fewer``, over all nodes if none does."""
    feas = [(n.cost[n.best], i) for i, n in enumerate(nodes) if n.feasible]
    if feas:
        i = min(feas)[1]
        return nodes[i], nodes[i].best
    if select == "rollout":
        covs = [choice_coverage(n.rollout_coverage, getattr(n, "judge_coverage", None)) for n in nodes]
        cands = [(*rollout_key(covs[i][b], n.violation[b]), i, int(b)) for i, n in enumerate(nodes)
                 for b in rollout_eligible(covs[i], n.violation_other, slack)]
        if cands and prefer_fewer > 0:
            for i in range(len(nodes)):  # nodes are in order of push count
                mine = [c for c in cands if c[2] == i]
                if mine and max(float(covs[i][c[3]]) for c in mine) >= prefer_fewer:
                    cands = mine
                    break
        if cands:
            _, _, i, b = min(cands)
            return nodes[i], int(b)
    i = int(np.argmin([n.violation[n.best] for n in nodes]))
    return nodes[i], nodes[i].best


def plan_push(scene: PushScene, dynamics: Dynamics, config: PushConfig | None = None, *, device: str = "cpu",
              progress: Optional[Callable[[dict], None]] = None, judge: Dynamics | None = None) -> PushPlan:
    """Plan a push: phase search, batched restarts, the best plan.

    Args:
        scene: the validated scene.
        dynamics: the learned model (:class:`~warp_sdf.planning.problem.Dynamics`).
        config: :class:`~warp_sdf.planning.push.PushConfig`.
        device: torch device of the problem.
        progress: called after each solver step with the solver's dict plus ``"pushes"``.
        judge: a second trained model whose open-loop execution must also cover the goal
            (:func:`~warp_sdf.planning.push.solve_push_node`); None: the model alone.
    Returns:
        :class:`PushPlan` (verdict ``"infeasible"`` with its least violation when no
        restart satisfies every constraint; it never raises for that).
    """
    cfg = config or PushConfig()
    t0 = time.perf_counter()

    def solve(pushes):
        cb = None if progress is None else (lambda info: progress({**info, "pushes": pushes}))
        return solve_push_node(scene, dynamics, pushes, cfg, device=device, progress=cb, judge=judge)

    nodes = search_phases(solve, cfg.max_push_phases)
    node, b = _pick(nodes, cfg.select, cfg.select_slack, cfg.prefer_fewer)
    tol = cfg.solver.violation_tol
    constraints = {k: float(v[b]) for k, v in node.term_max.items()}
    values = {k: float(np.abs(node.values[k][b]).max()) for k in node.term_max}
    tolerances = {k: float(node.tolerances[k]) for k in node.term_max}
    pusher = node.pusher_xy[b]
    obj = node.object_pose[b]
    viol = float(node.violation[b])
    return PushPlan(verdict="solved" if viol <= tol else "infeasible", phases=node.phases, pusher_xy=pusher[1:].copy(),
                    object_poses=obj.copy(), predicted_final_pose=obj[-1].copy(),
                    rollout_final_pose=node.rollout_pose[b, -1].copy(), rollout_coverage=float(node.rollout_coverage[b]),
                    violation=viol,
                    cost=float(node.cost[b]), constraints=constraints, constraint_values=values,
                    tolerances=tolerances, restart=node.restarts[b].tolist(), dt=float(cfg.dt),
                    seconds=time.perf_counter() - t0, nodes=[_node_summary(n) for n in nodes],
                    candidates=[{"pusher_xy": n.pusher_xy[:, 1:].copy(),
                                 "rollout_final_pose": (np.full((len(n.violation), 3), np.nan) if n.rollout_pose is None
                                                        else np.asarray(n.rollout_pose)[:, -1].copy())}
                                for n in nodes],
                    judge_coverage=float("nan") if node.judge_coverage is None else float(node.judge_coverage[b]))
