"""Plan checking: execute a plan in Newton and score it (paper Fig. 3 and Table 1 metrics).

* :func:`goal_coverage` is the exact pushing metric: the fraction of the
  object's planar footprint area inside the goal region, from the final pose,
  by polygon clipping (:func:`warp_sdf.sim.geometry.polygon_intersection_area`:
  ear-clipped triangles, triangle pairs clipped with Sutherland-Hodgman, areas
  summed). No grid.
* :func:`check_push_plan` runs a pusher trajectory open-loop from the scene's
  start with :func:`warp_sdf.sim.push_episode` and scores the end pose.
* :func:`check_hang_plan` drops the mug from a planned pose with
  :func:`warp_sdf.sim.hang_tests` and reports success and a collision-free start.

``warp-sdf check push|hang --plan PLAN.json [--rerun FILE.rrd] [--json OUT]``
reads a plan file; the JSON format is documented in docs/datasets.md
("Plan files") and in :func:`load_plan`.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from warp_sdf.errors import UsageError
from warp_sdf.sim.geometry import as_polygon as _as_polygon
from warp_sdf.sim.geometry import (
    box_polygon,
    box_signed_distance,
    polygon_area,
    polygon_intersection_area,
    transform_polygon,
)
from warp_sdf.sim.storage import write_json
from warp_sdf.sim.tasks import HangTask, PushTask

__all__ = [
    "PlanError",
    "goal_coverage",
    "footprint_of",
    "goal_polygon_of",
    "PushCheckResult",
    "HangCheckResult",
    "check_push_plan",
    "newton_probe",
    "newton_matches_reference",
    "NEWTON_PROBE_REFERENCE",
    "check_hang_plan",
    "load_plan",
    "add_arguments",
    "run",
]


class PlanError(UsageError):
    """A plan file cannot be used: missing, not JSON, or not a valid plan (the message names the file)."""


# ---------------------------------------------------------------------------- coverage


def goal_coverage(footprint_body, pose, goal_polygon) -> float:
    """Fraction of the object's footprint area inside the goal region, exactly.

    Args:
        footprint_body: (n, 2) the object's planar footprint in its own frame [m]
            (any simple polygon: boxes, L-shapes, ...).
        pose: SE(2) [x, y, theta] of the object's frame in the world [m, rad].
        goal_polygon: (m, 2) the goal region in the world [m] (any simple polygon).
    Returns:
        area(footprint ∩ goal) / area(footprint), in [0, 1].
    """
    world = transform_polygon(_as_polygon(footprint_body, "footprint_body"), pose)
    goal = _as_polygon(goal_polygon, "goal_polygon")
    area = abs(polygon_area(world))
    if area <= 0:
        raise ValueError("footprint_body has zero area")
    return float(min(1.0, max(0.0, polygon_intersection_area(world, goal) / area)))


# ---------------------------------------------------------------------------- adapters to the shapes module


def footprint_of(shape) -> np.ndarray:
    """The body-frame footprint polygon (n, 2) [m] of a shape object or an array."""
    if isinstance(shape, np.ndarray) or isinstance(shape, (list, tuple)):
        return _as_polygon(shape, "footprint")
    for attr in ("footprint", "polygon", "footprint_polygon"):
        v = getattr(shape, attr, None)
        if v is not None:
            return _as_polygon(v() if callable(v) else v, f"shape.{attr}")
    raise TypeError(f"cannot get a footprint polygon from {type(shape).__name__}")


def goal_polygon_of(goal) -> np.ndarray:
    """The world-frame goal polygon (m, 2) [m] of a goal object or an array."""
    if isinstance(goal, np.ndarray) or isinstance(goal, (list, tuple)):
        return _as_polygon(goal, "goal")
    for attr in ("polygon", "footprint", "vertices"):
        v = getattr(goal, attr, None)
        if v is not None:
            return _as_polygon(v() if callable(v) else v, f"goal.{attr}")
    raise TypeError(f"cannot get a goal polygon from {type(goal).__name__}")


# ---------------------------------------------------------------------------- executing plans


@dataclass
class PushCheckResult:
    """Outcome of an open-loop push execution.

    Attributes:
        coverage: fraction of the object's footprint area inside the goal at the end.
        final_pose: (3,) object pose [x, y, theta] at the end [m, rad].
        poses: (T, 3) object poses after each control step.
        contact: (T,) bool, pusher and object touched during the step.
        coverage_per_step: (T,) coverage after each step.
        pusher_clearance: with obstacles, the least distance [m] between the pusher's surface
            and an obstacle along its path (negative: it went into one; the kinematic pusher is
            not stopped by them), else None.
        object_in_obstacle: with obstacles, the largest share of the object's footprint inside
            an obstacle after any step (the simulator's contacts keep it near 0 unless the pusher
            squeezes the object against one), else None.
    """

    coverage: float
    final_pose: np.ndarray
    poses: np.ndarray
    contact: np.ndarray
    coverage_per_step: np.ndarray
    pusher_clearance: float | None = None
    object_in_obstacle: float | None = None

    @property
    def obstacle_hit(self) -> bool:
        """The pusher went more than 1 mm into an obstacle (False without obstacles)."""
        return self.pusher_clearance is not None and self.pusher_clearance < -1e-3

    def to_json(self) -> dict:
        out = {"coverage": self.coverage, "final_pose": self.final_pose.tolist(),
               "contact_steps": int(self.contact.sum()), "steps": int(len(self.poses))}
        if self.pusher_clearance is not None:
            out.update(pusher_clearance=self.pusher_clearance, object_in_obstacle=self.object_in_obstacle,
                       obstacle_hit=self.obstacle_hit)
        return out


def _box_of(obstacle) -> tuple:
    """``(center, half_extents, yaw)`` of an obstacle (anything with those attributes)."""
    return obstacle.center, obstacle.half_extents, float(getattr(obstacle, "yaw", 0.0))


def obstacle_clearances(obstacles, foot, poses, pusher_path, radius: float, samples: int = 4):
    """``(pusher_clearance, object_in_obstacle)`` of a push among ``obstacles`` (see
    :class:`PushCheckResult`): the pusher's path is checked at ``samples`` points per segment."""
    path = np.asarray(pusher_path, dtype=np.float64)
    f = np.linspace(0.0, 1.0, samples + 1)[:-1]
    pts = np.concatenate([(path[:-1, None] + f[None, :, None] * (path[1:, None] - path[:-1, None])).reshape(-1, 2),
                          path[-1:]])
    clear = min(float(box_signed_distance(*_box_of(o), pts).min()) for o in obstacles) - float(radius)
    area = abs(polygon_area(foot))
    inside = max(polygon_intersection_area(transform_polygon(foot, p), box_polygon(*_box_of(o))) / area
                 for o in obstacles for p in np.asarray(poses))
    return clear, float(inside)


@dataclass
class HangCheckResult:
    """Outcome of drop tests from planned mug poses (paper Table 1 metrics).

    Attributes:
        success: (P,) bool, came to rest on the hook and the start was collision-free.
        collision_free: (P,) bool, the start pose did not penetrate hook or ground.
        final_pose: (P, 7) mug poses where each outcome was decided (NaN for a start in collision).
        by_handle: (P,) bool, a success with the hook through the handle loop.
    """

    success: np.ndarray
    collision_free: np.ndarray
    final_pose: np.ndarray
    by_handle: np.ndarray

    def take(self, index) -> "HangCheckResult":
        """The outcomes of the poses ``index`` (an int keeps a length-1 result; a slice or index array as numpy)."""
        k = slice(index, index + 1) if isinstance(index, (int, np.integer)) else index
        return HangCheckResult(success=self.success[k], collision_free=self.collision_free[k],
                               final_pose=self.final_pose[k], by_handle=self.by_handle[k])

    def to_json(self) -> dict:
        return {"success": self.success.tolist(), "by_handle": self.by_handle.tolist(),
                "collision_free": self.collision_free.tolist(), "final_pose": self.final_pose.tolist()}


def _get(scene, key, default=None):
    if isinstance(scene, Mapping):
        return scene.get(key, default)
    return getattr(scene, key, default)


#: :func:`newton_probe` where the project's results were checked (2026-12-25, Newton 1.8.0, Warp 1.19.0): this
#: repository's CPU VM (AMD EPYC) and two H100 hosts (Intel Xeon), in fresh processes and in CUDA planning processes
#: alike. An evaluation whose rows carry another probe executes plans in another Newton: its coverages are not
#: comparable with docs/results.md's (the Fig. 3 rows of two earlier card hosts did not reproduce here).
NEWTON_PROBE_REFERENCE = (0.0526434, -0.0065305, -0.3039936)


def newton_matches_reference(probe, tol: float = 1e-6) -> bool:
    """Whether ``probe`` (a :func:`newton_probe`) is :data:`NEWTON_PROBE_REFERENCE`, to ``tol`` [m, rad]."""
    p = np.asarray(probe, dtype=np.float64).reshape(-1)
    return p.shape == (3,) and bool(np.all(np.abs(p - np.asarray(NEWTON_PROBE_REFERENCE)) <= tol))


def newton_probe() -> list:
    """The final pose ``[x, y, theta]`` of one fixed push executed in Newton with the check's physics.

    A fingerprint of the Newton execution a process gets (an L-shape pushed off its centre for 12 steps of the
    task's ``dt``: contact, sliding and a turn): the evaluation keeps it in every row, computed right after the
    row's check, so rows made on two machines, or by two processes, say whether their checks can be compared
    (``scripts/recheck_newton.py``: the plans of rows made on a card did not reproduce on the CPU VM).
    Deterministic within one machine; a fraction of a second.
    """
    from warp_sdf import sim
    from warp_sdf.sim.shapes import l_shape
    from warp_sdf.sim.tasks import PushTask

    task = PushTask()
    path = np.stack([np.linspace(-0.0733, -0.0, 12), np.full(12, 0.03)], 1)
    poses = sim.push_episode(l_shape(0.12, 0.10, 0.05, 0.04), 0.015, path, object_pose0=(0.0, 0.0, 0.0),
                             dt=task.dt, friction=task.friction, pusher_xy0=(-0.08, 0.03), config=task.scene_config())
    return [round(float(v), 7) for v in np.asarray(poses)[-1]]


def check_push_plan(scene, pusher_xy_plan, *, goal=None, pusher_xy0=None, dt: float | None = None,
                    friction: float | None = None, task: PushTask | None = None, rec=None,
                    prefix: str = "check/push") -> PushCheckResult:
    """Execute a planned pusher trajectory open-loop in Newton and score it.

    Args:
        scene: mapping (or object) with ``shape`` (a :class:`warp_sdf.sim.PushShape`),
            ``pusher_radius`` [m], ``object_pose0`` (3,) [m, rad] and, unless
            ``goal`` is given, ``goal`` (a GoalRegion or an (m, 2) world polygon); optional
            ``obstacles`` (static boxes, see :class:`warp_sdf.sim.scenes.PushBatch`).
        pusher_xy_plan: (T, 2) pusher centres at the end of each control step [m].
        goal: overrides ``scene["goal"]``.
        pusher_xy0: (2,) pusher start [m]; the plan's first waypoint when None.
        dt: control step [s]; friction: Coulomb coefficient; None: the task's.
        task: the :class:`~warp_sdf.sim.tasks.PushTask` (physics, and the grid of the
            recording unless the scene has ``grid``); None: ``PushTask()``.
        rec: optional rerun recording (:func:`warp_sdf.viz.new_recording`).
        prefix: entity prefix in the recording.
    Returns:
        :class:`PushCheckResult`; ``coverage`` is :func:`goal_coverage` at the final pose.
    """
    from warp_sdf import sim

    task = PushTask() if task is None else task
    dt = task.dt if dt is None else dt
    friction = task.friction if friction is None else friction
    shape = _get(scene, "shape")
    if shape is None:
        raise ValueError("scene must provide 'shape' (a PushShape)")
    radius = _get(scene, "pusher_radius")
    if radius is None or not float(radius) > 0:
        raise ValueError(f"scene['pusher_radius'] must be a positive radius [m], got {radius!r}")
    pose0 = np.asarray(_get(scene, "object_pose0", (0.0, 0.0, 0.0)), dtype=np.float64)
    if pose0.shape != (3,):
        raise ValueError(f"scene['object_pose0'] must be [x, y, theta], got shape {pose0.shape}")
    plan = np.asarray(pusher_xy_plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or len(plan) < 1:
        raise ValueError(f"pusher_xy_plan must have shape (T >= 1, 2), got {plan.shape}")
    goal = goal if goal is not None else _get(scene, "goal")
    if goal is None:
        raise ValueError("a goal is needed: pass goal= or put 'goal' in the scene")
    goal_poly = goal_polygon_of(goal)
    foot = footprint_of(shape)
    obstacles = list(_get(scene, "obstacles", None) or [])
    poses, contact = sim.push_episode(shape, float(radius), plan, object_pose0=pose0, dt=dt, friction=friction,
                                      pusher_xy0=pusher_xy0, config=task.scene_config(), return_contact=True,
                                      obstacles=obstacles or None)
    poses = np.asarray(poses, dtype=np.float64)
    per_step = np.array([goal_coverage(foot, p, goal_poly) for p in poses])
    clear = inside = None
    if obstacles:
        full = plan if pusher_xy0 is None else np.vstack([np.asarray(pusher_xy0, dtype=np.float64).reshape(1, 2), plan])
        clear, inside = obstacle_clearances(obstacles, foot, np.vstack([pose0[None], poses]), full, float(radius))
    result = PushCheckResult(coverage=float(per_step[-1]), final_pose=poses[-1].copy(), poses=poses,
                             contact=np.asarray(contact, bool), coverage_per_step=per_step,
                             pusher_clearance=clear, object_in_obstacle=inside)
    if rec is not None:
        from warp_sdf import viz

        grid = _get(scene, "grid") or task.grid()
        sc = {"object_pose": poses, "pusher_xy": plan, "contact": result.contact}
        if grid is not None:
            sc["sdf_object"] = shape.sdf(grid).detach().cpu().numpy()
            import warp_sdf as ws

            sc["sdf_pusher"] = ws.sdf_sphere(grid, radius=float(radius)).detach().cpu().numpy()
        viz.record_push_episode(rec, prefix, sc, grid=grid, object_mesh=shape.mesh(), pusher_radius=float(radius),
                                goal_polygon=goal_poly, extra_scalars={"coverage": per_step})
    return result


def check_hang_plan(mug, hook, pose, *, task: HangTask | None = None, rec=None,
                    prefix: str = "check/hang") -> HangCheckResult:
    """Drop the mug from planned pose(s) next to the static hook in Newton.

    Args:
        mug: :class:`warp_sdf.sim.MugShape` (or trimesh in the mug's frame).
        hook: :class:`warp_sdf.sim.HookShape` (or trimesh, world frame).
        pose: (7,) or (P, 7) SE(3) mug poses [x, y, z, qx, qy, qz, qw].
        task: the :class:`~warp_sdf.sim.tasks.HangTask` whose drop-test physics to use;
            None: ``HangTask()``.
        rec: optional rerun recording.
    Returns:
        :class:`HangCheckResult` with (P,) success and start collision-freeness.
    """
    from warp_sdf import sim

    q = np.asarray(pose, dtype=np.float64)
    if q.shape == (7,):
        q = q[None]
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"pose must be (7,) or (P, 7) [x, y, z, qx, qy, qz, qw], got shape {np.shape(pose)}")
    task = HangTask() if task is None else task
    res = sim.hang_tests([mug] * len(q), [hook] * len(q), q, config=task.scene_config())
    out = HangCheckResult(success=np.asarray(res.success, bool),
                          collision_free=np.asarray(res.start_collision_free, bool),
                          final_pose=np.asarray(res.final_pose, np.float64),
                          by_handle=np.asarray(res.by_handle, bool))
    if rec is not None:
        from warp_sdf import viz

        viz.record_hang_scene(rec, prefix, mug.mesh() if hasattr(mug, "mesh") else mug,
                              hook.mesh() if hasattr(hook, "mesh") else hook, q, success=out.success,
                              collision_free=out.collision_free, final_poses=out.final_pose)
    return out


# ---------------------------------------------------------------------------- plan files and CLI


def _push_shape_from(spec: Mapping[str, Any]):
    from warp_sdf.sim import shapes

    if not isinstance(spec, Mapping):
        raise TypeError(f"plan['shape'] must be an object, got {type(spec).__name__}")
    kind = spec.get("kind")
    if "seed" in spec:
        return shapes.sample_push_shape(int(spec["seed"]), kind=kind)
    p = dict(spec.get("params", {}))
    height = float(spec.get("height", 0.06))
    if kind == "box":
        return shapes.box_shape(float(p["size_x"]), float(p["size_y"]), height)
    if kind == "l_shape":
        return shapes.l_shape(float(p["size_x"]), float(p["size_y"]), float(p["arm_x"]), float(p["arm_y"]), height)
    raise ValueError(f"plan['shape'] needs 'seed', or kind 'box' / 'l_shape' with params, got {dict(spec)!r}")


def _goal_from(spec):
    from warp_sdf.sim import shapes

    if isinstance(spec, Mapping):
        if "polygon" in spec:
            return _as_polygon(spec["polygon"], "plan['goal']['polygon']")
        if "center" in spec:
            return shapes.goal_region(center=spec["center"], half_extent=float(spec.get("half_extent",
                                                                                          shapes.GOAL_HALF_EXTENT)))
    raise ValueError(f"plan['goal'] must be {{'center': [x, y], 'half_extent': h}} or {{'polygon': [...]}}, got {spec!r}")


def _dataclass_from(cls, sampler, spec, name):
    if not isinstance(spec, Mapping):
        raise TypeError(f"plan['{name}'] must be an object, got {type(spec).__name__}")
    if "seed" in spec:
        return sampler(int(spec["seed"]))
    return cls(**spec)


def load_plan(path) -> dict:
    """Read and validate a plan file (JSON). Formats (units m, s, rad)::

        {"task": "push",
         "shape": {"kind": "box", "params": {"size_x": 0.08, "size_y": 0.05}, "height": 0.06}
                  | {"kind": "l_shape", "params": {"size_x", "size_y", "arm_x", "arm_y"}, "height": h}
                  | {"seed": 3, "kind": null},          # sample_push_shape(3, kind)
         "pusher_radius": 0.02,
         "object_pose0": [x, y, theta],
         "goal": {"center": [x, y], "half_extent": 0.075} | {"polygon": [[x, y], ...]},
         "pusher_xy0": [x, y],                          # optional, default pusher_xy[0]
         "pusher_xy": [[x, y], ...],                    # (T, 2), end of each control step
         "task_config": {PushTask fields},              # optional, default PushTask()
         "dt": 0.1}                                     # optional, short for task_config.dt

        {"task": "hang",
         "mug": {MugShape fields} | {"seed": 5},
         "hook": {HookShape fields} | {"seed": 6},
         "mug_pose": [x, y, z, qx, qy, qz, qw]  or  "mug_poses": [[...], ...],
         "task_config": {HangTask fields}}              # optional, default HangTask()

    Returns:
        The decoded dict with ``shape`` / ``goal`` / ``mug`` / ``hook`` resolved to objects
        and ``task_config`` to a :class:`~warp_sdf.sim.tasks.PushTask` / ``HangTask``.
    """
    from warp_sdf.sim import shapes

    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise PlanError(f"plan file {path} does not exist") from None
    except IsADirectoryError:
        raise PlanError(f"plan file {path} is a directory, not a JSON file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise PlanError(f"cannot read plan file {path}: {e}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise PlanError(f"{path} is not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None
    if not isinstance(raw, dict) or raw.get("task") not in ("push", "hang"):
        raise PlanError(f"{path}: a plan file is a JSON object with task 'push' or 'hang'")
    out = dict(raw)
    try:
        if raw["task"] == "push":
            for key in ("shape", "pusher_radius", "object_pose0", "goal", "pusher_xy"):
                if key not in raw:
                    raise PlanError(f"{path}: push plan is missing {key!r}")
            out["shape"] = _push_shape_from(raw["shape"])
            out["goal"] = _goal_from(raw["goal"])
            task = dict(raw.get("task_config") or {})
            if "dt" in raw:
                if "dt" in task and float(task["dt"]) != float(raw["dt"]):
                    raise PlanError(f"{path}: 'dt' ({raw['dt']}) and 'task_config.dt' ({task['dt']}) differ")
                task["dt"] = raw["dt"]
            out["task_config"] = PushTask.from_mapping(task)
        else:
            for key in ("mug", "hook"):
                if key not in raw:
                    raise PlanError(f"{path}: hang plan is missing {key!r}")
            if "mug_pose" not in raw and "mug_poses" not in raw:
                raise PlanError(f"{path}: hang plan needs 'mug_pose' or 'mug_poses'")
            out["mug"] = _dataclass_from(shapes.MugShape, shapes.sample_mug, raw["mug"], "mug")
            out["hook"] = _dataclass_from(shapes.HookShape, shapes.sample_hook, raw["hook"], "hook")
            out["task_config"] = HangTask.from_mapping(raw.get("task_config") or {})
    except PlanError:
        raise
    except KeyError as e:
        raise PlanError(f"{path}: a field is missing: {e}") from None
    except (TypeError, ValueError) as e:
        raise PlanError(f"{path}: {e}") from None
    return out


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    """Arguments of ``warp-sdf check push|hang``."""
    parser.add_argument("--plan", required=True, help="plan file (JSON, see docs/datasets.md 'Plan files')")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a recording of the execution")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the result as JSON")


def run(args) -> int:
    """Entry point of ``warp-sdf check push|hang``; returns the exit code."""
    plan = load_plan(args.plan)
    if plan["task"] != args.subcommand:
        raise PlanError(f"{args.plan} is a {plan['task']!r} plan, not {args.subcommand!r}: "
                        f"run warp-sdf check {plan['task']}")
    rec = None
    if args.rerun:
        from warp_sdf import viz

        rec = viz.new_recording(args.rerun, application_id=f"warp_sdf_check_{args.subcommand}",
                                config={k: v for k, v in json.loads(Path(args.plan).read_text()).items()})
    task = plan["task_config"]
    if args.subcommand == "push":
        scene = {"shape": plan["shape"], "pusher_radius": float(plan["pusher_radius"]),
                 "object_pose0": plan["object_pose0"], "goal": plan["goal"]}
        res = check_push_plan(scene, plan["pusher_xy"], pusher_xy0=plan.get("pusher_xy0"), task=task, rec=rec)
        out = res.to_json()
        print(f"coverage {res.coverage:.4f} (final pose {np.round(res.final_pose, 4).tolist()}, "
              f"{int(res.contact.sum())} contact steps of {len(res.poses)})")
    else:
        pose = plan.get("mug_poses", plan.get("mug_pose"))
        res = check_hang_plan(plan["mug"], plan["hook"], pose, task=task, rec=rec)
        out = res.to_json()
        print(f"hang success {res.success.tolist()} (by the handle {res.by_handle.tolist()}), "
              f"start collision-free {res.collision_free.tolist()}")
    if rec is not None:
        rec.flush()
        print(f"recording: {args.rerun}")
    if args.json:
        write_json(args.json, out)  # strict JSON: a NaN pose (a start in collision) is null
    return 0
