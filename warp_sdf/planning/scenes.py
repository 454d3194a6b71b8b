"""Pushing scenes for planning and evaluation (paper sec. 7.2, Fig. 2): type, JSON files, generator.

A :class:`PushScene` is what the planner is given: the object (a
:class:`warp_sdf.sim.PushShape`) at its observed pose, a spherical pusher of some radius
at its start, and a square goal region on the table. :func:`sample_push_scene` draws
evaluation scenes like the paper's: a box or an L-shape of random size and pose (the
dataset's shape samplers), a pusher of random radius, the goal region (the same square
for every scene, large enough for every object) placed beside the object so that it
must be pushed: at the start at most ``max_start_coverage`` of the object lies in the
goal, and its centre is at most ``max_travel`` from where it must get to. Large
L-shapes that must turn to fit need more than one push phase in some scenes.

Scene files (JSON, units m and rad)::

    {"format": "warp-sdf-push-scene", "format_version": 1,
     "shape": {"kind": "box", "params": {"size_x": 0.08, "size_y": 0.05}, "height": 0.06}
              | {"kind": "l_shape", "params": {"size_x", "size_y", "arm_x", "arm_y"}, "height": h}
              | {"kind": "t_shape" | ..., "seed": 3},       # sample_push_shape(3, kind)
     "pusher_radius": 0.02,
     "object_pose0": [x, y, theta],
     "pusher_xy0": [x, y],
     "goal": {"center": [x, y], "half_extent": 0.075},
     "table_half_extent": 0.3,                             # optional
     "obstacles": [{"center": [x, y], "half_extents": [hx, hy], "yaw": 0.0, "height": 0.05}],  # optional
     "seed": 0, "index": 3}                                # optional provenance

Obstacles (paper 7.2.5) are static boxes on the table: the planner keeps object and pusher out
of them (H_coll), the simulator's object collides with them, and the check reports how close
the (kinematic) pusher came to each (:func:`warp_sdf.sim.check.check_push_plan`).

:func:`load_push_scene` validates a file and raises :class:`warp_sdf.errors.UsageError`
naming it for malformed JSON, missing or ill-typed fields, an object or goal off the
table, a goal too small for the object at any yaw, a pusher starting inside the object, or an
obstacle off the table or overlapping the object, the pusher's start or the goal region.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from warp_sdf.errors import UsageError

__all__ = [
    "PushScene",
    "Obstacle",
    "place_obstacle",
    "SCENE_FORMAT",
    "TABLE_HALF_EXTENT",
    "sample_push_scene",
    "sample_push_scenes",
    "load_push_scene",
    "save_push_scene",
    "push_scene_from_dict",
    "fits_at_some_yaw",
]

SCENE_FORMAT = "warp-sdf-push-scene"
#: The table is |x|, |y| <= this [m] (as in the pushing dataset).
TABLE_HALF_EXTENT = 0.3


def _rotate(points: np.ndarray, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return points @ np.array([[c, s], [-s, c]])


def _polygon_signed_distance(poly: np.ndarray, p: np.ndarray) -> float:
    """Signed distance [m] from point p to the simple polygon poly (n, 2): negative inside."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
    d = np.sqrt((((a + t[:, None] * ab) - p) ** 2).sum(1)).min()
    # even-odd rule for inside
    inside = False
    for (x0, y0), (x1, y1) in zip(a, b):
        if (y0 > p[1]) != (y1 > p[1]):
            x = x0 + (p[1] - y0) * (x1 - x0) / (y1 - y0)
            if x > p[0]:
                inside = not inside
    return -d if inside else d


def fits_at_some_yaw(footprint: np.ndarray, half_extent: float, steps: int = 180) -> bool:
    """Whether the footprint (n, 2) fits in a square of half side ``half_extent`` at some yaw
    (checked at ``steps`` yaws over 90 degrees; the square is symmetric under quarter turns)."""
    for k in range(steps):
        pts = _rotate(footprint, 0.5 * math.pi * k / steps)
        ext = pts.max(0) - pts.min(0)
        if ext[0] <= 2 * half_extent and ext[1] <= 2 * half_extent:
            return True
    return False


@dataclass
class Obstacle:
    """A static box on the table (world frame).

    Attributes:
        center: ``(2,)`` [m]. half_extents: ``(2,)`` half sides along its own x, y [m].
        yaw: its rotation about z [rad]. height: [m] (the simulator's box; the planner's SDF is 2D).
    """

    center: np.ndarray
    half_extents: np.ndarray
    yaw: float = 0.0
    height: float = 0.05

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(2)
        self.half_extents = np.asarray(self.half_extents, dtype=np.float64).reshape(2)
        self.yaw, self.height = float(self.yaw), float(self.height)
        if not (np.all(np.isfinite(self.center)) and math.isfinite(self.yaw)):
            raise ValueError(f"an obstacle's center and yaw must be finite, got {self.center}, {self.yaw}")
        if not (np.all(self.half_extents > 0) and np.all(np.isfinite(self.half_extents))):
            raise ValueError(f"an obstacle's half_extents must be positive [m], got {self.half_extents.tolist()}")
        if not (self.height > 0 and math.isfinite(self.height)):
            raise ValueError(f"an obstacle's height must be positive [m], got {self.height}")

    @property
    def pose(self) -> np.ndarray:
        """``(3,)`` [x, y, yaw]."""
        return np.array([self.center[0], self.center[1], self.yaw])

    def polygon(self, inflate: float = 0.0) -> np.ndarray:
        """(4, 2) counter-clockwise corners in the world [m], the half sides grown by ``inflate``."""
        from warp_sdf.sim.geometry import box_polygon

        return box_polygon(self.center, self.half_extents + float(inflate), self.yaw)

    def shape(self):
        """The box as a :class:`warp_sdf.sim.PushShape` in its own frame (its SDF, its mesh)."""
        from warp_sdf.sim import shapes

        return shapes.box_shape(2 * float(self.half_extents[0]), 2 * float(self.half_extents[1]), self.height)

    def distance(self, xy) -> float:
        """Signed distance [m] from the point ``xy`` to the box's outline (negative inside)."""
        from warp_sdf.sim.geometry import box_signed_distance

        return float(box_signed_distance(self.center, self.half_extents, self.yaw, xy)[0])

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "half_extents": self.half_extents.tolist(), "yaw": self.yaw,
                "height": self.height}


def _overlap(footprint_world: np.ndarray, obstacle: "Obstacle", inflate: float = 0.0) -> float:
    """Area fraction of the world footprint inside the obstacle grown by ``inflate`` (a convex box)."""
    from warp_sdf.sim import check

    return float(check.goal_coverage(footprint_world, np.zeros(3), obstacle.polygon(inflate)))


@dataclass
class PushScene:
    """One pushing problem.

    Attributes:
        shape: the object, a :class:`warp_sdf.sim.PushShape` (origin at its footprint centroid).
        pusher_radius: sphere radius [m].
        object_pose0: ``(3,)`` observed pose [x, y, theta] of the object [m, rad].
        pusher_xy0: ``(2,)`` pusher start centre [m].
        goal: a :class:`warp_sdf.sim.GoalRegion` (square, world frame).
        table_half_extent: the table is |x|, |y| <= this [m].
        shape_spec: how the shape is written to JSON (see the module docstring).
        seed, index: provenance of a generated scene (None otherwise).
        obstacles: static :class:`Obstacle` boxes on the table (none by default).
    """

    shape: Any
    pusher_radius: float
    object_pose0: np.ndarray
    pusher_xy0: np.ndarray
    goal: Any
    table_half_extent: float = TABLE_HALF_EXTENT
    shape_spec: Optional[dict] = None
    seed: Optional[int] = None
    index: Optional[int] = None
    obstacles: tuple = ()

    def __post_init__(self):
        self.object_pose0 = np.asarray(self.object_pose0, dtype=np.float64).reshape(3)
        self.pusher_xy0 = np.asarray(self.pusher_xy0, dtype=np.float64).reshape(2)
        self.pusher_radius = float(self.pusher_radius)
        if self.shape_spec is None:
            self.shape_spec = _spec_of(self.shape)
        self.obstacles = tuple(self.obstacles)

    def footprint_at(self, pose) -> np.ndarray:
        """(n, 2) the object's footprint at the world pose ``[x, y, theta]`` [m]."""
        pose = np.asarray(pose, dtype=np.float64)
        return _rotate(np.asarray(self.shape.footprint), float(pose[2])) + pose[:2]

    @property
    def footprint_world(self) -> np.ndarray:
        """(n, 2) the object's footprint at its observed pose [m]."""
        return self.footprint_at(self.object_pose0)

    def coverage(self, pose) -> float:
        """Fraction of the object inside the goal at the world pose ``[x, y, theta]`` (exact,
        polygon clipping: :func:`warp_sdf.sim.check.goal_coverage`)."""
        from warp_sdf.sim import check

        return check.goal_coverage(self.shape.footprint, np.asarray(pose, dtype=np.float64), self.goal.polygon)

    def start_coverage(self) -> float:
        """Fraction of the object inside the goal at the start."""
        return self.coverage(self.object_pose0)

    def validate(self, where: str = "scene") -> "PushScene":
        """Raise :class:`UsageError` (prefixed by ``where``) for a scene the planner cannot use."""
        t = float(self.table_half_extent)
        if not (self.pusher_radius > 0 and math.isfinite(self.pusher_radius)):
            raise UsageError(f"{where}: pusher_radius must be a positive number [m], got {self.pusher_radius}")
        if not (np.all(np.isfinite(self.object_pose0)) and np.all(np.isfinite(self.pusher_xy0))):
            raise UsageError(f"{where}: object_pose0 and pusher_xy0 must be finite")
        fw = self.footprint_world
        if np.abs(fw).max() > t:
            raise UsageError(f"{where}: the object is off the table (a footprint corner at "
                             f"{np.round(fw[np.abs(fw).max(1).argmax()], 4).tolist()} m; the table is |x|, |y| <= {t} m)")
        if np.abs(self.pusher_xy0).max() + self.pusher_radius > t:
            raise UsageError(f"{where}: the pusher starts off the table at {np.round(self.pusher_xy0, 4).tolist()} m")
        gp = np.asarray(self.goal.polygon)
        if np.abs(gp).max() > t + 1e-9:
            raise UsageError(f"{where}: the goal region reaches off the table (|x|, |y| <= {t} m)")
        if not fits_at_some_yaw(np.asarray(self.shape.footprint), float(self.goal.half_extent)):
            raise UsageError(f"{where}: the goal region (half side {self.goal.half_extent} m) is smaller than the "
                             f"object: its footprint fits at no yaw")
        d = _polygon_signed_distance(fw, self.pusher_xy0)
        if d < self.pusher_radius:
            raise UsageError(f"{where}: the pusher starts inside the object (its centre is {d:.4f} m from the "
                             f"object's outline, radius {self.pusher_radius:.4f} m)")
        for k, ob in enumerate(self.obstacles):
            name = f"{where}: obstacle {k}"
            if np.abs(ob.polygon()).max() > t:
                raise UsageError(f"{name} reaches off the table (|x|, |y| <= {t} m)")
            if _overlap(fw, ob) > 0:
                raise UsageError(f"{name} overlaps the object at its start")
            if ob.distance(self.pusher_xy0) < self.pusher_radius:
                raise UsageError(f"{name} overlaps the pusher at its start")
            if _overlap(gp, ob) > 0:
                raise UsageError(f"{name} overlaps the goal region (the goal must be free to reach)")
        return self

    def to_dict(self) -> dict:
        """The scene file's JSON object."""
        out = {"format": SCENE_FORMAT, "format_version": 1, "shape": dict(self.shape_spec),
               "pusher_radius": self.pusher_radius, "object_pose0": self.object_pose0.tolist(),
               "pusher_xy0": self.pusher_xy0.tolist(),
               "goal": {"center": [float(v) for v in self.goal.center], "half_extent": float(self.goal.half_extent)},
               "table_half_extent": float(self.table_half_extent)}
        if self.seed is not None:
            out["seed"] = int(self.seed)
        if self.index is not None:
            out["index"] = int(self.index)
        if self.obstacles:
            out["obstacles"] = [ob.to_dict() for ob in self.obstacles]
        return out

    def check_dict(self) -> dict:
        """The mapping :func:`warp_sdf.sim.check_push_plan` takes as its scene."""
        return {"shape": self.shape, "pusher_radius": self.pusher_radius, "object_pose0": self.object_pose0,
                "goal": self.goal.polygon, "obstacles": list(self.obstacles)}


def _spec_of(shape) -> dict:
    if shape.kind in ("box", "l_shape"):
        return {"kind": shape.kind, "params": {k: float(v) for k, v in shape.params.items()},
                "height": float(shape.height)}
    raise UsageError(f"a {shape.kind!r} shape needs an explicit shape_spec ({{'kind', 'seed'}}) to be written")


def _shape_from_spec(spec, where):
    from warp_sdf.sim import shapes

    if not isinstance(spec, Mapping):
        raise UsageError(f"{where}: 'shape' must be an object, got {type(spec).__name__}")
    kind = spec.get("kind")
    try:
        if "seed" in spec:
            return shapes.sample_push_shape(int(spec["seed"]), kind=kind)
        p = spec.get("params")
        if not isinstance(p, Mapping):
            raise UsageError(f"{where}: 'shape' needs 'params' (or a 'seed'), got {dict(spec)!r}")
        height = float(spec.get("height", 0.06))
        if kind == "box":
            return shapes.box_shape(float(p["size_x"]), float(p["size_y"]), height)
        if kind == "l_shape":
            return shapes.l_shape(float(p["size_x"]), float(p["size_y"]), float(p["arm_x"]), float(p["arm_y"]), height)
    except UsageError:
        raise
    except KeyError as e:
        raise UsageError(f"{where}: 'shape' params miss {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise UsageError(f"{where}: bad 'shape': {e}") from None
    raise UsageError(f"{where}: 'shape' kind must be 'box' or 'l_shape' with params, or any kind with a 'seed'; "
                     f"got {kind!r}")


def _vector(raw, key, n, where):
    if key not in raw:
        raise UsageError(f"{where}: missing {key!r}")
    try:
        v = np.asarray(raw[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"{where}: {key!r} must be a list of {n} numbers, got {raw[key]!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise UsageError(f"{where}: {key!r} must be a list of {n} finite numbers, got {raw[key]!r}")
    return v


def push_scene_from_dict(raw: Mapping, where: str = "scene") -> PushScene:
    """A validated :class:`PushScene` from a scene file's JSON object."""
    from warp_sdf.sim import shapes

    if not isinstance(raw, Mapping):
        raise UsageError(f"{where}: a scene is a JSON object, got {type(raw).__name__}")
    if raw.get("format", SCENE_FORMAT) != SCENE_FORMAT:
        raise UsageError(f"{where}: format must be {SCENE_FORMAT!r}, got {raw.get('format')!r}")
    if "shape" not in raw:
        raise UsageError(f"{where}: missing 'shape'")
    shape = _shape_from_spec(raw["shape"], where)
    try:
        radius = float(raw["pusher_radius"])
    except KeyError:
        raise UsageError(f"{where}: missing 'pusher_radius'") from None
    except (TypeError, ValueError):
        raise UsageError(f"{where}: 'pusher_radius' must be a number [m], got {raw['pusher_radius']!r}") from None
    pose0 = _vector(raw, "object_pose0", 3, where)
    p0 = _vector(raw, "pusher_xy0", 2, where)
    g = raw.get("goal")
    if not isinstance(g, Mapping) or "center" not in g:
        raise UsageError(f"{where}: 'goal' must be {{'center': [x, y], 'half_extent': h}}, got {g!r}")
    center = _vector(g, "center", 2, where + " goal")
    try:
        half = float(g.get("half_extent", shapes.GOAL_HALF_EXTENT))
        goal = shapes.goal_region(center=tuple(center), half_extent=half)
    except (TypeError, ValueError) as e:
        raise UsageError(f"{where}: bad 'goal': {e}") from None
    try:
        table = float(raw.get("table_half_extent", TABLE_HALF_EXTENT))
    except (TypeError, ValueError):
        raise UsageError(f"{where}: 'table_half_extent' must be a number [m]") from None
    obstacles = _obstacles_from(raw.get("obstacles", []), where)
    scene = PushScene(shape=shape, pusher_radius=radius, object_pose0=pose0, pusher_xy0=p0, goal=goal,
                      table_half_extent=table, shape_spec=dict(raw["shape"]), seed=raw.get("seed"),
                      index=raw.get("index"), obstacles=obstacles)
    return scene.validate(where)


def _obstacles_from(raw, where) -> tuple:
    if not isinstance(raw, (list, tuple)):
        raise UsageError(f"{where}: 'obstacles' must be a list of {{'center', 'half_extents', 'yaw', 'height'}}, "
                         f"got {type(raw).__name__}")
    out = []
    for k, o in enumerate(raw):
        name = f"{where} obstacle {k}"
        if not isinstance(o, Mapping):
            raise UsageError(f"{name}: an obstacle is an object {{'center': [x, y], 'half_extents': [hx, hy]}}, "
                             f"got {o!r}")
        center = _vector(o, "center", 2, name)
        half = _vector(o, "half_extents", 2, name)
        try:
            out.append(Obstacle(center, half, yaw=float(o.get("yaw", 0.0)), height=float(o.get("height", 0.05))))
        except (TypeError, ValueError) as e:
            raise UsageError(f"{name}: {e}") from None
    return tuple(out)


def load_push_scene(path) -> PushScene:
    """Read and validate a scene file; errors are :class:`UsageError` naming the file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise UsageError(f"{p}: cannot read the scene file ({e.strerror or e})") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise UsageError(f"{p}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    return push_scene_from_dict(raw, str(p))


def save_push_scene(scene: PushScene, path) -> None:
    """Write a scene file (JSON)."""
    Path(path).write_text(json.dumps(scene.to_dict(), indent=1) + "\n")


def _travel(footprint: np.ndarray, xy: np.ndarray, center: np.ndarray, half: float, yaws: int = 72) -> float:
    """Least distance [m] the centre ``xy`` must move for the footprint to lie in the square goal
    (centre ``center``, half side ``half``), over ``yaws`` yaws of the object (inf if none fits)."""
    best = math.inf
    for k in range(yaws):
        foot = _rotate(footprint, 2 * math.pi * k / yaws)
        lo, hi = foot.min(0), foot.max(0)
        c_lo, c_hi = center - half - lo, center + half - hi  # centres with the footprint inside
        if np.all(c_hi >= c_lo):
            gap = np.maximum(np.maximum(c_lo - xy, xy - c_hi), 0.0)
            best = min(best, float(np.linalg.norm(gap)))
    return best


def sample_push_scene(seed: int, index: int = 0, *, kind: Optional[str] = None, max_travel: float = 0.16,
                      max_start_coverage: float = 0.05, start_half_extent: float = 0.12,
                      table_half_extent: float = TABLE_HALF_EXTENT, attempts: int = 1000) -> PushScene:
    """Draw evaluation scene ``index`` of the stream ``seed`` (deterministic).

    Args:
        seed: the stream's seed; scene ``index`` draws from
            ``SeedSequence(seed, spawn_key=(index,))``, so any scene can be drawn alone.
        index: scene number within the stream.
        kind: ``"box"``, ``"l_shape"`` (None: either, equally likely) or an out-of-distribution
            kind of :data:`warp_sdf.sim.shapes.PUSH_OOD_KINDS`.
        max_travel: the object's centre is at most this far from the nearest position at which
            it lies in the goal at some yaw (so an object may have to turn as well) [m].
        max_start_coverage: at most this fraction of the object lies in the goal at the start.
        start_half_extent: the object's start centre is uniform in |x|, |y| <= this [m].
        table_half_extent: the table's half side [m]; goal and pusher lie on it.
        attempts: redraws of goal and pusher positions before the shape is redrawn.
    Returns:
        A validated :class:`PushScene`.
    """
    from warp_sdf.sim import shapes

    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))
    h = float(shapes.GOAL_HALF_EXTENT)
    for _ in range(100):
        shape_seed = int(rng.integers(2 ** 31))
        shape = shapes.sample_push_shape(shape_seed, kind=kind)
        if not fits_at_some_yaw(np.asarray(shape.footprint), h):
            continue
        spec = _spec_of(shape) if shape.kind in ("box", "l_shape") else {"kind": shape.kind, "seed": shape_seed}
        radius = shapes.sample_pusher_radius(rng)
        r_obj = float(shape.radius)
        for _ in range(attempts):
            xy = rng.uniform(-start_half_extent, start_half_extent, size=2)
            theta = float(rng.uniform(-math.pi, math.pi))
            pose0 = np.array([xy[0], xy[1], theta])
            # goal centre: beside the object; its centre must travel at most max_travel to the
            # nearest centre at which the footprint lies in the goal, at the best of 72 yaws
            direction = float(rng.uniform(-math.pi, math.pi))
            dist = float(rng.uniform(h, h + r_obj + max_travel))
            center = xy + dist * np.array([math.cos(direction), math.sin(direction)])
            if np.abs(center).max() + h > table_half_extent:
                continue
            if _travel(np.asarray(shape.footprint), xy, center, h) > max_travel:
                continue
            goal = shapes.goal_region(center=(float(center[0]), float(center[1])), half_extent=h)
            from warp_sdf.sim import check

            if check.goal_coverage(shape.footprint, pose0, goal.polygon) > max_start_coverage:
                continue
            a = float(rng.uniform(-math.pi, math.pi))
            p0 = xy + (r_obj + radius + float(rng.uniform(0.02, 0.08))) * np.array([math.cos(a), math.sin(a)])
            if np.abs(p0).max() + radius > table_half_extent:
                continue
            scene = PushScene(shape=shape, pusher_radius=radius, object_pose0=pose0, pusher_xy0=p0, goal=goal,
                              table_half_extent=table_half_extent, shape_spec=spec, seed=int(seed), index=int(index))
            return scene.validate(f"scene {seed}/{index}")
    raise RuntimeError(f"no valid push scene for seed {seed}, index {index} (kind {kind!r})")


def sample_push_scenes(count: int, seed: int, *, kind: Optional[str] = None, **kwargs) -> list:
    """Scenes ``0 .. count-1`` of the stream ``seed`` (see :func:`sample_push_scene`)."""
    return [sample_push_scene(seed, i, kind=kind, **kwargs) for i in range(int(count))]


def place_obstacle(scene: PushScene, seed: int, *, half_range=(0.015, 0.04), near=(0.04, 0.10),
                   clearance: float = 0.01, attempts: int = 2000) -> PushScene:
    """``scene`` with one box obstacle beside the straight way from the object to the goal
    (deterministic in ``seed`` and the scene's index): half sides uniform in ``half_range``, any
    yaw, its centre at a uniform fraction of the segment from the object's start centre to the
    goal centre, offset sideways by ``near`` [m] (either side), at least ``clearance`` from the
    object, the pusher's start and the goal, on the table. So the obstacle is in the way of a
    careless push but never blocks the goal (paper 7.2.5: generalisation to an obstacle on the
    table, no new model)."""
    import dataclasses

    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x0B5, int(scene.index or 0))))
    a = np.asarray(scene.object_pose0[:2], dtype=np.float64)
    b = np.asarray(scene.goal.center, dtype=np.float64)
    d = b - a
    n = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-9)
    for _ in range(attempts):
        half = rng.uniform(*half_range, size=2)
        c = a + rng.uniform(0.2, 0.8) * d + rng.choice([-1.0, 1.0]) * rng.uniform(*near) * n
        ob = Obstacle(c, half, yaw=float(rng.uniform(-math.pi, math.pi)))
        if np.abs(ob.polygon()).max() > scene.table_half_extent:
            continue
        if _overlap(scene.footprint_world, ob, clearance) > 0 or _overlap(np.asarray(scene.goal.polygon), ob,
                                                                          clearance) > 0:
            continue
        if ob.distance(scene.pusher_xy0) < scene.pusher_radius + clearance:
            continue
        return dataclasses.replace(scene, obstacles=scene.obstacles + (ob,)).validate(
            f"scene {scene.seed}/{scene.index} with an obstacle")
    raise RuntimeError(f"no place for an obstacle in scene {scene.seed}/{scene.index}")
