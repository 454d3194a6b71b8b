"""Dataset generation in Newton: ``warp-sdf datagen push|hang``.

::

    warp-sdf datagen push --config small|paper --seed S --out DIR [--scenes N] [--workers N] [--ray] [--rerun FILE.rrd]
    warp-sdf datagen hang --config small|paper --seed S --out DIR [--scenes SPLIT=N[,SPLIT=N]] [--workers N] [--ray]
                          [--rerun FILE.rrd]

A job is cut into shards of whole scenes; shard ``k`` draws every random number
from ``np.random.SeedSequence(seed, spawn_key=(k,))`` (one child sequence per
scene), so its content depends on (config, seed, k) only, never on the worker
count or on which process ran it. Shards are written atomically and listed in
the manifest as they finish (see :mod:`warp_sdf.sim.storage`), so rerunning the
same command resumes an interrupted run; a finished shard is never redone.

Pushing (paper sec. 7.2): per scene a box or L-shape, a spherical pusher and a
start pose on the table. An episode is a sequence of straight pushes, each aimed
roughly at the object's current centre (direction drawn around a persistent
per-episode heading, plus a lateral offset), started clear of the object, until
the object's centre leaves the table or ``max_pushes`` is reached. All scenes of
a shard are worlds of ONE Newton model (:class:`warp_sdf.sim.scenes.PushBatch`)
stepped continuously, never reset: between pushes each pusher travels around
its object outside the object's bounding circle to the next start (these
transfer steps are simulated but not stored). Stored per step: object pose,
pusher position, contact flag, push index.

Hanging (paper sec. 7.1): per scene a mug and a hook; mug poses are drawn
uniformly in the box X around the hook (position uniform, orientation uniform on
SO(3)) in chunks of ``poses_per_scene`` and dropped in Newton until a chunk holds a
success; that chunk's poses and labels are stored, so every stored scene has at
least one success. Uniform poses succeed in about 1 % of drops, and a few mug /
hook pairs (a handle hole narrower than the bar) never do: a pair without a
success after ``max_drops`` drops is replaced by a fresh draw of mug and hook
(``scene.redraws`` counts them; pair k > 0 draws from its own stream, see
:func:`hang_pair_rng`). The scenes of a shard are searched together, each batched
Newton call holding about ``round_drops`` drops.

Stored: poses, labels, shape parameters and body-frame SDFs (``shape.sdf(grid)``,
computed with the kernel core), never rendered grids.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from warp_sdf.errors import UsageError
from warp_sdf.sim import storage
from warp_sdf.sim.geometry import footprints_inside_box
from warp_sdf.sim.tasks import HangTask, PushTask, mug_body_grid

__all__ = [
    "PushDatagenConfig",
    "HangDatagenConfig",
    "push_config",
    "hang_config",
    "ShardTask",
    "plan_shards",
    "generate_push_shard",
    "generate_hang_shard",
    "hang_pair_rng",
    "generate",
    "record_dataset",
    "add_arguments",
    "parse_scenes",
    "run",
]


# ---------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class PushDatagenConfig(PushTask):
    """Pushing dataset job (units m, s, rad): the task (:class:`~warp_sdf.sim.tasks.PushTask`:
    ``grid_lo``, ``grid_hi``, ``grid_shape``, ``dt``, ``friction``, ``table_half_extent``,
    ``pusher_speed``) and the job's own fields.

    Attributes:
        name: preset name ("small" or "paper").
        splits: split name -> scene count (paper: 14,975 scenes).
        scenes_per_shard: scenes per shard (also per batched Newton call).
        start_half_extent: start positions are uniform in |x|, |y| <= this [m].
        approach_gap: free distance between the pusher and the object's
            bounding circle at the start of a push [m].
        push_steps: moving steps per push (paper: 10 of 21 mm); rest_steps: still steps after it.
        max_pushes: pushes per episode at most.
        heading_noise: std of a push's direction around the episode heading [rad].
        offset_noise: std of the lateral aim offset, as a fraction of the
            object's bounding radius ("roughly towards the centre").
        transfer_speed: pusher speed while it moves around the object to the
            next push's start (not stored) [m/s].
        transfer_clearance: extra distance from the object's bounding circle
            kept during a transfer [m].
        stop_at_grid_edge: end a push, and its episode, at the step after which
            the object's footprint would no longer lie wholly inside X_h (that
            step is not stored): the rendered SDF there would not hold the whole
            object.
        sdf_dtype: dtype of the stored SDFs.
    """

    name: str = "paper"
    splits: dict = field(default_factory=lambda: {"train": 14975})
    scenes_per_shard: int = 512
    start_half_extent: float = 0.12
    approach_gap: float = 0.01
    push_steps: int = 10
    rest_steps: int = 2
    max_pushes: int = 8
    heading_noise: float = 0.5
    offset_noise: float = 0.35
    transfer_speed: float = 0.5
    transfer_clearance: float = 0.01
    stop_at_grid_edge: bool = True
    sdf_dtype: str = "float32"


@dataclass(frozen=True)
class HangDatagenConfig(HangTask):
    """Mug-hanging dataset job (units m, rad): the task (:class:`~warp_sdf.sim.tasks.HangTask`:
    ``grid_half_extent``, ``grid_shape``, ``pose_margin``, the drop-test physics) and the
    job's own fields.

    Attributes:
        name: preset name.
        splits: split -> scene count (paper: 1600 train / 400 test / 150 eval).
        scenes_per_shard: scenes per shard.
        poses_per_scene: labelled mug poses stored per scene (paper: 20); poses are
            drawn and labelled in chunks of this size.
        max_drops: drops of one mug / hook pair without a success before the pair
            is replaced by a fresh draw (a multiple of ``poses_per_scene``).
        max_redraws: fresh draws per scene at most; a scene still without a success
            after them is stored with ``found_success = False`` (its last chunk).
        round_drops: drops per batched Newton call while searching (the active
            scenes share it; at least one chunk per scene).
        sdf_dtype: dtype of the stored SDFs.
    """

    name: str = "paper"
    splits: dict = field(default_factory=lambda: {"train": 1600, "test": 400, "eval": 150})
    scenes_per_shard: int = 25
    poses_per_scene: int = 20
    max_drops: int = 1000
    max_redraws: int = 20
    round_drops: int = 2000
    sdf_dtype: str = "float32"


def push_config(name: str) -> PushDatagenConfig:
    """The push preset ``name``: "paper" (14,975 scenes) or "small" (tests/CI)."""
    if name == "paper":
        return PushDatagenConfig()
    if name == "small":
        return PushDatagenConfig(name="small", splits={"train": 6}, scenes_per_shard=2, grid_shape=(48, 48),
                                 push_steps=6, max_pushes=3)
    raise ValueError(f"config must be 'small' or 'paper', got {name!r}")


def hang_config(name: str) -> HangDatagenConfig:
    """The hang preset ``name``: "paper" (1600/400/150 scenes) or "small"."""
    if name == "paper":
        return HangDatagenConfig()
    if name == "small":
        return HangDatagenConfig(name="small", splits={"train": 4, "test": 2}, scenes_per_shard=2,
                                 poses_per_scene=6, max_drops=60, max_redraws=2, round_drops=120,
                                 grid_shape=(20, 20, 20))
    raise ValueError(f"config must be 'small' or 'paper', got {name!r}")


#: Job fields that a stored config without the key had (see ``sim.tasks.LEGACY_DEFAULTS``):
#: push data before ``stop_at_grid_edge`` ran on past the grid.
_LEGACY_JOB_DEFAULTS = {"push": {"stop_at_grid_edge": False}, "hang": {}}


def _config_from_dict(kind: str, d: dict):
    """The job config of a stored ``config`` dict; keys it lacks take the values of the rules then."""
    from warp_sdf.sim.tasks import LEGACY_DEFAULTS

    cls = PushDatagenConfig if kind == "push" else HangDatagenConfig
    names = {f.name for f in dataclasses.fields(cls)}
    legacy = {**LEGACY_DEFAULTS[kind], **_LEGACY_JOB_DEFAULTS[kind]}
    if kind == "hang" and "rest_speed" in d:
        legacy.pop("settle_time", None)
    d = {**{k: v for k, v in legacy.items() if k not in d}, **d}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
    return cls(**kw)


# ---------------------------------------------------------------------------- shards


@dataclass(frozen=True)
class ShardTask:
    """One unit of work: ``scene_count`` scenes of ``split`` starting at ``first_scene``."""

    index: int
    split: str
    first_scene: int
    scene_count: int


def plan_shards(config) -> list[ShardTask]:
    """Cut every split into shards of ``config.scenes_per_shard`` scenes, in order."""
    if config.scenes_per_shard < 1:
        raise ValueError(f"scenes_per_shard must be >= 1, got {config.scenes_per_shard}")
    tasks = []
    for split, count in config.splits.items():
        if count < 0:
            raise ValueError(f"splits[{split!r}] must be >= 0, got {count}")
        for first in range(0, count, config.scenes_per_shard):
            tasks.append(ShardTask(len(tasks), split, first, min(config.scenes_per_shard, count - first)))
    return tasks


def _scene_rngs(seed: int, task: ShardTask) -> list[np.random.Generator]:
    ss = np.random.SeedSequence(int(seed), spawn_key=(int(task.index),))
    return [np.random.default_rng(s) for s in ss.spawn(task.scene_count)]


def _params_of(obj, prefix: str) -> dict[str, Any]:
    """Scalar parameters of a shape (its ``to_dict()``), flattened to ``prefix.key`` entries."""
    d = obj.to_dict() if hasattr(obj, "to_dict") else {
        f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if not f.name.startswith("_")}
    out: dict[str, Any] = {}

    def visit(key, v):
        if isinstance(v, dict):
            for k2, v2 in v.items():
                visit(f"{key}.{k2}", v2)
        elif isinstance(v, (bool, int, float, str, np.number, np.bool_)):
            out[key] = v
        # lists (footprints) are stored as their own padded arrays, not here

    for k, v in d.items():
        visit(f"{prefix}.{k}", v)
    return out


def _stack_params(dicts: list[dict]) -> dict[str, np.ndarray]:
    """Columns over scenes; a numeric key that some shapes lack (an L-shape's arm) is NaN there."""
    keys = sorted(set().union(*dicts)) if dicts else []
    out = {}
    for k in keys:
        vals = [d.get(k) for d in dicts]
        present = [v for v in vals if v is not None]
        if all(isinstance(v, str) for v in present):
            out[k] = np.array([v if v is not None else "" for v in vals])
        else:
            out[k] = np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)
    return out


def _footprint(shape) -> np.ndarray:
    from warp_sdf.sim.check import footprint_of

    return footprint_of(shape)


def _sdf_numpy(shape, grid, dtype) -> np.ndarray:
    phi = shape.sdf(grid)
    if hasattr(phi, "detach"):
        phi = phi.detach().cpu().numpy()
    return np.asarray(phi, dtype=dtype)


# ---------------------------------------------------------------------------- pushing


def _pusher_sdf(grid, radius: float, dtype) -> np.ndarray:
    """Body-frame SDF of the spherical pusher on the 2D grid: the slice through its centre (a disc)."""
    import warp_sdf as ws

    return ws.sdf_sphere(grid, radius=float(radius)).detach().cpu().numpy().astype(dtype)


def _plan_push(rng: np.random.Generator, centre: np.ndarray, radius_obj: float, pusher_radius: float,
               heading: float, config: PushDatagenConfig) -> tuple[np.ndarray, np.ndarray]:
    """A straight push roughly at ``centre``: (start (2,), path (push+rest, 2)) [m]."""
    direction = heading + config.heading_noise * rng.standard_normal()
    d = np.array([math.cos(direction), math.sin(direction)])
    perp = np.array([-d[1], d[0]])
    offset = config.offset_noise * radius_obj * rng.standard_normal()
    start = centre - d * (radius_obj + pusher_radius + config.approach_gap) + perp * offset
    step = config.step_length
    k = np.arange(1, config.push_steps + 1)[:, None]
    moving = start + d * step * k
    path = np.concatenate([moving, np.repeat(moving[-1:], config.rest_steps, axis=0)], axis=0)
    return start, path


def generate_push_shard(config: PushDatagenConfig, seed: int, task: ShardTask,
                        progress: Callable[[int], None] | None = None) -> dict:
    """Simulate one shard of push episodes. Returns ``{"scene": {...}, "step": {...}, "step_offsets": ...}``."""
    from warp_sdf import sim

    grid = config.grid()
    rngs = _scene_rngs(seed, task)
    n = task.scene_count
    shapes, radii, pose0, heading = [], np.zeros(n), np.zeros((n, 3)), np.zeros(n)
    for i, rng in enumerate(rngs):
        shapes.append(sim.sample_push_shape(rng))
        radii[i] = float(sim.sample_pusher_radius(rng))
        h = config.start_half_extent
        pose0[i] = [rng.uniform(-h, h), rng.uniform(-h, h), rng.uniform(-math.pi, math.pi)]
        heading[i] = rng.uniform(-math.pi, math.pi)
    feet = [_footprint(s) for s in shapes]
    r_obj = np.array([float(s.radius) for s in shapes])  # bounding radius about the body origin [m]
    vmax = max(len(f) for f in feet)
    foot = np.full((n, max(vmax, 8), 2), np.nan, np.float32)
    for i, f in enumerate(feet):
        foot[i, : len(f)] = f
    foot_count = np.array([len(f) for f in feet], np.int32)
    if config.stop_at_grid_edge and not footprints_inside_box(pose0, foot, foot_count, config.grid_lo,
                                                               config.grid_hi).all():
        raise ValueError(f"start_half_extent={config.start_half_extent} m puts objects partly outside the grid "
                         f"{config.grid_lo}..{config.grid_hi} at their start: shrink it or grow the grid")

    # One Newton model per shard, stepped continuously: every world follows its own
    # queue of waypoints (push, rest, then a transfer around the object to the next
    # push's start, clear of it). Only push and rest steps are stored.
    plans = [_plan_push(rngs[i], pose0[i, :2], r_obj[i], radii[i], heading[i], config) for i in range(n)]
    batch = _push_batch(shapes, radii, pose0, np.stack([pl[0] for pl in plans]), config)
    mode = ["push"] * n
    queue = [list(pl[1]) for pl in plans]
    pending: list[Any] = [None] * n
    push_k = np.zeros(n, np.int64)
    left_grid = np.zeros(n, bool)
    transfer_steps = np.zeros(n, np.int64)
    transfer_contacts = np.zeros(n, np.int64)
    rows: list[dict[str, list]] = [{"object_pose": [], "pusher_xy": [], "contact": [], "push_index": []}
                                   for _ in range(n)]

    def add_row(i, obj, pxy, touch, k):
        r = rows[i]
        r["object_pose"].append(np.asarray(obj, np.float64).copy())
        r["pusher_xy"].append(np.asarray(pxy, np.float64).copy())
        r["contact"].append(bool(touch))
        r["push_index"].append(int(k))

    for i in range(n):  # start row of the first push: object at rest, pusher at its start
        add_row(i, pose0[i], plans[i][0], False, 0)
    pose = pose0.copy()
    step_count = 0
    while any(m != "done" for m in mode):
        target = batch.pusher_xy
        for i in range(n):
            if queue[i]:
                target[i] = queue[i][0]
        pose, touch = batch.step(target)
        step_count += 1
        # the stored footprint (float32, as a reader sees it) wholly inside X_h after the step
        inside = footprints_inside_box(pose, foot, foot_count, config.grid_lo, config.grid_hi)
        for i in range(n):
            if mode[i] == "done":
                continue
            queue[i].pop(0)
            if mode[i] == "push" and config.stop_at_grid_edge and not inside[i]:
                # the object would leave X_h, where its rendered SDF is cut off: this row is
                # not stored, the push and the episode end here
                push_k[i] += 1
                left_grid[i] = True
                mode[i] = "done"
                continue
            if mode[i] == "push":
                add_row(i, pose[i], target[i], touch[i], push_k[i])
            else:
                transfer_steps[i] += 1
                transfer_contacts[i] += int(touch[i])
            if queue[i]:
                continue
            if mode[i] == "push":
                push_k[i] += 1
                if np.any(np.abs(pose[i, :2]) > config.table_half_extent) or push_k[i] >= config.max_pushes:
                    mode[i] = "done"
                    continue
                start, path = _plan_push(rngs[i], pose[i, :2], r_obj[i], radii[i], heading[i], config)
                clearance = r_obj[i] + radii[i] + config.approach_gap + config.transfer_clearance
                queue[i] = list(_transfer_path(target[i], start, pose[i, :2], clearance,
                                               config.transfer_speed * config.dt))
                pending[i] = (start, path)
                mode[i] = "transfer"
            else:
                start, path = pending[i]
                add_row(i, pose[i], start, False, push_k[i])
                queue[i] = list(path)
                mode[i] = "push"
        if progress:
            progress(0)
    left_table = np.array([np.any(np.abs(np.asarray(r["object_pose"][-1][:2])) > config.table_half_extent)
                           for r in rows])
    rows = [{k: np.asarray(v) for k, v in r.items()} for r in rows]
    rows = [[r] for r in rows]

    step = {key: np.concatenate([np.concatenate([r[key] for r in rows[i]]) for i in range(n)])
            for key in ("object_pose", "pusher_xy", "contact", "push_index")}
    step["object_pose"] = step["object_pose"].astype(np.float32)
    step["push_index"] = step["push_index"].astype(np.int16)
    step["pusher_xy"] = step["pusher_xy"].astype(np.float32)
    lengths = [sum(len(r["contact"]) for r in rows[i]) for i in range(n)]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

    scene = {
        "object_pose0": pose0.astype(np.float32),
        "pusher_radius": radii.astype(np.float32),
        "heading": heading.astype(np.float32),
        "left_table": left_table,
        "push_count": push_k.astype(np.int32),
        "transfer_steps": transfer_steps.astype(np.int32),
        "transfer_contacts": transfer_contacts.astype(np.int32),
        "footprint": foot,
        "footprint_count": foot_count,
        "sdf_object": np.stack([_sdf_numpy(s, grid, config.sdf_dtype) for s in shapes]),
        "sdf_pusher": np.stack([_pusher_sdf(grid, r, config.sdf_dtype) for r in radii]),
    }
    if config.stop_at_grid_edge:  # (without the rule the format is that of the datasets before it)
        scene["left_grid"] = left_grid
    for k, v in _stack_params([_params_of(s, "shape") for s in shapes]).items():
        scene[k] = v
    return {"scene": scene, "step": step, "step_offsets": offsets}


def _push_batch(shapes, radii, pose0, pusher_xy0, task: PushTask):
    """N worlds of one Newton model (:class:`warp_sdf.sim.scenes.PushBatch`) with the task's physics."""
    from warp_sdf.sim.scenes import PushBatch

    return PushBatch(shapes, radii, pose0, pusher_xy0, task.scene_config())


def _transfer_path(p_from, p_to, centre, clearance: float, spacing: float) -> np.ndarray:
    """Waypoints (K, 2) from ``p_from`` to ``p_to`` that stay >= ``clearance`` from ``centre``.

    Radially out to the clearance circle, along its shorter arc, radially in to ``p_to``;
    consecutive waypoints are at most ``spacing`` apart [m]. Ends exactly at ``p_to``.
    """
    c = np.asarray(centre, np.float64)
    p0, p1 = np.asarray(p_from, np.float64), np.asarray(p_to, np.float64)
    a0 = math.atan2(*(p0 - c)[::-1])
    a1 = math.atan2(*(p1 - c)[::-1])
    radius = max(clearance, np.linalg.norm(p0 - c), np.linalg.norm(p1 - c))
    q0 = c + radius * np.array([math.cos(a0), math.sin(a0)])
    q1 = c + radius * np.array([math.cos(a1), math.sin(a1)])
    da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    pts = [p0]

    def line(a, b):
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        return [a + (b - a) * (j / k) for j in range(1, k + 1)]

    pts += line(p0, q0)
    k = max(1, int(math.ceil(abs(da) * radius / spacing)))
    pts += [c + radius * np.array([math.cos(a0 + da * j / k), math.sin(a0 + da * j / k)]) for j in range(1, k + 1)]
    pts += line(q1, p1)
    out = np.asarray(pts[1:])
    out[-1] = p1
    return out


# ---------------------------------------------------------------------------- hanging


def _uniform_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) xyzw quaternions uniform on SO(3) (Shoemake)."""
    u1, u2, u3 = rng.random(n), rng.random(n), rng.random(n)
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    return np.stack([a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2),
                     b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)], axis=1)


def _run_hangs(mugs, hooks, poses, task: HangTask):
    """One batched Newton call of drop tests (:class:`warp_sdf.sim.HangResult`)."""
    from warp_sdf import sim

    return sim.hang_tests(mugs, hooks, poses, config=task.scene_config())


def hang_pair_rng(seed: int, task: ShardTask, scene: int, redraw: int) -> np.random.Generator:
    """The random stream of a hanging scene's ``redraw``-th mug / hook pair.

    Its first draws are ``sim.sample_mug`` then ``sim.sample_hook``. The pair's poses
    follow in batches (positions, then orientations, per batched Newton call) whose
    sizes depend on the shard's search (``round_drops`` and how many of its scenes are
    still searching), so the poses are deterministic for a config but are not a
    function of this stream alone. Pair 0 is the scene's own stream
    (:func:`_scene_rngs`); a redrawn pair k > 0 has the child sequence
    ``(task.index, scene, k)`` of ``seed``.

    Args:
        seed: the dataset seed.
        task: the scene's shard.
        scene: index of the scene within the shard.
        redraw: ``scene.redraws`` of the stored scene for the stored pair.
    """
    if redraw == 0:
        return _scene_rngs(seed, task)[scene]
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(task.index), int(scene), int(redraw))))


def generate_hang_shard(config: HangDatagenConfig, seed: int, task: ShardTask,
                        progress: Callable[[int], None] | None = None) -> dict:
    """Label one shard of hanging scenes. Returns ``{"scene": {...}}``.

    Per scene, chunks of ``poses_per_scene`` uniform poses are drawn and dropped until
    a chunk holds a success (see the module docstring); all active scenes of the shard
    share each batched Newton call.
    """
    from warp_sdf import sim

    n, p = task.scene_count, config.poses_per_scene
    if config.max_drops < p or config.round_drops < p:
        raise ValueError(f"max_drops and round_drops must be >= poses_per_scene={p}, "
                         f"got {config.max_drops} and {config.round_drops}")
    if config.max_drops % p:
        raise ValueError(f"max_drops must be a multiple of poses_per_scene={p} (drops come in chunks of it), "
                         f"got {config.max_drops}")
    if config.max_redraws < 0:
        raise ValueError(f"max_redraws must be >= 0, got {config.max_redraws}")
    rngs = _scene_rngs(seed, task)
    mugs, hooks, grids = [None] * n, [None] * n, [None] * n

    def draw(i):
        mugs[i] = sim.sample_mug(rngs[i])
        hooks[i] = sim.sample_hook(rngs[i])
        grids[i] = config.grid(hooks[i])

    for i in range(n):
        draw(i)
    poses = np.zeros((n, p, 7))
    success = np.zeros((n, p), bool)
    free = np.zeros((n, p), bool)
    final = np.zeros((n, p, 7))
    by_handle = np.zeros((n, p), bool)
    decided_at = np.zeros((n, p))
    drops = np.zeros(n, np.int64)  # drops of the current pair, in whole chunks
    redraws = np.zeros(n, np.int32)
    active = list(range(n))
    while active:
        per_scene = max(1, config.round_drops // (p * len(active)))
        batch, counts = [], []
        for i in active:
            c = min(per_scene, -(-(config.max_drops - drops[i]) // p))
            region = config.pose_region(hooks[i])
            lo = np.maximum(region[0], grids[i].lo)
            hi = np.minimum(region[1], grids[i].hi)
            q = np.concatenate([rngs[i].uniform(lo, hi, size=(c * p, 3)), _uniform_quaternions(rngs[i], c * p)], axis=1)
            batch.append(q)
            counts.append(c)
        res = _run_hangs([mugs[i] for j, i in enumerate(active) for _ in range(counts[j] * p)],
                         [hooks[i] for j, i in enumerate(active) for _ in range(counts[j] * p)],
                         np.concatenate(batch), config)
        s_all = res.success
        still, at = [], 0
        for j, i in enumerate(active):
            c = counts[j]
            s = s_all[at:at + c * p].reshape(c, p)
            hit = np.flatnonzero(s.any(axis=1))
            k = int(hit[0]) if len(hit) else c - 1  # the chunk to keep: the first success, else the last
            sl = slice(at + k * p, at + (k + 1) * p)
            poses[i], success[i], free[i], final[i] = (batch[j][k * p:(k + 1) * p], res.success[sl],
                                                       res.start_collision_free[sl], res.final_pose[sl])
            by_handle[i], decided_at[i] = res.by_handle[sl], res.time[sl]
            at += c * p
            drops[i] += (k + 1) * p  # up to the first successful chunk, else all c
            if len(hit):
                continue  # done
            if drops[i] >= config.max_drops:
                if redraws[i] == config.max_redraws:
                    continue  # given up: stored with found_success False
                redraws[i] += 1
                rngs[i] = hang_pair_rng(seed, task, i, int(redraws[i]))
                draw(i)
                drops[i] = 0
            still.append(i)
        active = still
        if progress:
            progress(0)
    scene = {
        "mug_pose": poses.astype(np.float32),
        "final_pose": final.astype(np.float32),
        "success": success,
        "collision_free": free,
        "drops": drops,
        # every replaced pair used exactly max_drops (a multiple of the chunk size)
        "total_drops": redraws.astype(np.int64) * config.max_drops + drops,
        "redraws": redraws,
        "found_success": success.any(axis=1),
        "grid_lo": np.array([g.lo for g in grids], np.float32),
        "grid_hi": np.array([g.hi for g in grids], np.float32),
        # the mug observed with its own frame at the centre of X (pose (c, identity)):
        # sampled on X shifted by -c, i.e. in the mug's frame (the frame rule of sim.tasks)
        "sdf_mug": np.stack([_sdf_numpy(m, mug_body_grid(grids[i].lo, grids[i].hi, grids[i].shape), config.sdf_dtype)
                             for i, m in enumerate(mugs)]),
        "sdf_hook": np.stack([_sdf_numpy(h, grids[i], config.sdf_dtype) for i, h in enumerate(hooks)]),
    }
    if config.rest_speed > 0:  # (without the rest test the format is that of the datasets before it)
        scene["by_handle"] = by_handle
        scene["decided_at"] = decided_at.astype(np.float32)
    scene.update(_stack_params([_params_of(m, "mug") for m in mugs]))
    scene.update(_stack_params([_params_of(h, "hook") for h in hooks]))
    return {"scene": scene}


# ---------------------------------------------------------------------------- orchestration


_GENERATORS = {"push": "generate_push_shard", "hang": "generate_hang_shard"}


def _config_for(kind: str, name: str):
    if kind == "push":
        return push_config(name)
    if kind == "hang":
        return hang_config(name)
    raise ValueError(f"kind must be 'push' or 'hang', got {kind!r}")


def _shard_stats(kind: str, data: dict, config) -> dict:
    sc = data["scene"]
    if kind == "push":
        st = data["step"]
        return {"steps": int(len(st["contact"])), "contact_steps": int(st["contact"].sum()),
                "left_table": int(sc["left_table"].sum()), "left_grid": int(sc.get("left_grid", np.zeros(0)).sum())}
    # collision-free drops not at rest and not on the ground by the time limit (judged where they were then)
    decided_at = sc.get("decided_at", np.zeros_like(sc["success"], np.float32))
    at_limit = sc["collision_free"] & (decided_at >= float(config.settle_time) - 1e-6) & (config.rest_speed > 0)
    return {"poses": int(sc["success"].size), "successes": int(sc["success"].sum()),
            "by_handle": int(sc.get("by_handle", np.zeros(0, bool)).sum()), "at_time_limit": int(at_limit.sum()),
            "collision_free": int(sc["collision_free"].sum()), "found_success": int(sc["found_success"].sum()),
            "drops": int(sc["drops"].sum()), "total_drops": int(sc["total_drops"].sum()),
            "redraws": int(sc["redraws"].sum())}


def _shard_job(kind: str, config_dict: dict, seed: int, task: ShardTask, root: str, ds_id: str,
               compress: bool, threads: int | None) -> dict:
    """Generate and write one shard; runs in the parent, a spawned worker, or a Ray task."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    config = _config_from_dict(kind, config_dict)
    t0 = time.perf_counter()
    data = globals()[_GENERATORS[kind]](config, seed, task)
    seconds = time.perf_counter() - t0
    entry = storage.write_shard(root, ds_id, kind, task.index, task.split, task.first_scene, data["scene"],
                                data.get("step"), data.get("step_offsets"), compress)
    entry["seconds"] = round(seconds, 3)
    entry["pid"] = os.getpid()
    entry.update(_shard_stats(kind, data, config))
    return entry


def _job_star(args):
    return _shard_job(*args)


def _worker_init() -> None:
    """A pool worker: Ctrl-C is the parent's to handle (it stops the pool; the worker would
    print its own traceback from inside Warp), and Warp starts without its banner."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from warp_sdf._quiet import init_warp

    init_warp()


def _warm_kernels(kind: str, config, seed: int) -> None:
    """Run the shard generator on one scene, discarding it, so that every Warp module the
    workers load (the kernel core's and Newton's) is compiled into the shared kernel cache
    by this process alone. A hang scene gets one chunk of drops and no redraws."""
    import dataclasses

    small = dataclasses.replace(config, scenes_per_shard=1)
    if kind == "hang":
        small = dataclasses.replace(small, max_drops=config.poses_per_scene, max_redraws=0,
                                    round_drops=config.poses_per_scene)
    split = next(iter(config.splits)) if getattr(config, "splits", None) else "train"
    globals()[_GENERATORS[kind]](small, seed, ShardTask(index=0, split=split, first_scene=0, scene_count=1))


class _TestInterrupt(RuntimeError):
    """Raised by the ``fail_after`` test hook to simulate a killed run."""


def generate(kind: str, config, seed: int, out, workers: int = 1, use_ray: bool = False,
             max_shards: int | None = None, compress: bool = True, progress: bool = True,
             fail_after: int | None = None, ray_init: dict | None = None) -> dict:
    """Generate (or resume) a dataset in ``out``.

    Args:
        kind: "push" or "hang".
        config: :class:`PushDatagenConfig` / :class:`HangDatagenConfig`.
        seed: run seed; shard k uses ``SeedSequence(seed, spawn_key=(k,))``.
        out: dataset directory.
        workers: processes (spawn); 1 runs in this process. With ``use_ray`` the
            number of Ray tasks in flight.
        use_ray: run shards as Ray tasks (``ray.init`` from ``ray_init`` kwargs,
            or the ``RAY_ADDRESS`` cluster when set).
        max_shards: stop cleanly after this many new shards (rest resumable).
        compress: deflate shards.
        progress: show a tqdm bar.
        fail_after: test hook; raise after this many shards were recorded.
    Returns:
        dict with ``done`` (shards written by this call), ``pending`` (left),
        ``complete``, ``seconds``, ``root``.
    """
    if kind not in _GENERATORS:
        raise ValueError(f"kind must be 'push' or 'hang', got {kind!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    tasks = plan_shards(config)
    writer = storage.DatasetWriter(out, kind, config, int(seed), planned_shards=len(tasks), compress=compress)
    now, then = storage.source_revision(), writer.manifest.get("source")
    if now and then and now != then and writer.manifest["shards"]:
        import warnings

        warnings.warn(f"resuming {writer.root} (started at {then}) from source {now}: shards may come from "
                      "different code; see manifest['runs']", stacklevel=2)
    pending = writer.pending([t.index for t in tasks])
    todo = [t for t in tasks if t.index in set(pending)]
    if max_shards is not None:
        todo = todo[: max(0, int(max_shards))]
    writer.add_run({"workers": workers, "ray": bool(use_ray), "cpu_count": os.cpu_count(),
                    "started_at": time.strftime("%Y-%m-%dT%H:%M:%S"), "planned_now": len(todo)})
    cfg = dataclasses.asdict(config)
    threads = 1 if (workers > 1 or use_ray) else None
    jobs = [(kind, cfg, int(seed), t, str(writer.root), writer.id, compress, threads) for t in todo]
    t0 = time.perf_counter()
    done = 0
    bar = None
    if progress and jobs:
        from tqdm import tqdm

        bar = tqdm(total=sum(t.scene_count for t in todo), unit="scene", desc=f"datagen {kind}",
                   dynamic_ncols=True, file=sys.stderr)

    def _record(entry):
        nonlocal done
        writer.record(entry)
        done += 1
        if bar is not None:
            bar.update(entry["scene_count"])
        if fail_after is not None and done >= fail_after:
            raise _TestInterrupt(f"test hook: stopped after {done} shards")

    try:
        if not jobs:
            pass
        elif use_ray:
            _run_ray(jobs, workers, _record, ray_init)
        elif workers == 1:
            for job in jobs:
                _record(_shard_job(*job))
        else:
            import multiprocessing as mp

            # compile every kernel the workers need once, here, before they start: else each
            # spawned worker compiles the same modules at the same time
            _warm_kernels(kind, config, seed)
            ctx = mp.get_context("spawn")
            from warp_sdf._signals import sigterm_as_interrupt

            with sigterm_as_interrupt(), ctx.Pool(processes=min(workers, len(jobs)), initializer=_worker_init) as pool:
                for entry in pool.imap_unordered(_job_star, jobs):
                    _record(entry)
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    writer.update_run({"shards": done, "seconds": round(seconds, 2),
                       "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")})
    left = writer.pending([t.index for t in tasks])
    if not left and not writer.manifest.get("complete"):
        writer.finish(_summary(kind, writer.manifest))
    return {"done": done, "pending": len(left), "complete": not left, "seconds": seconds, "root": str(writer.root)}


def _run_ray(jobs, workers: int, record, ray_init: dict | None) -> None:
    import ray

    started = False
    if not ray.is_initialized():
        kw = dict(ray_init or {})
        if not os.environ.get("RAY_ADDRESS"):
            kw.setdefault("num_cpus", max(1, workers))
        kw.setdefault("include_dashboard", False)
        kw.setdefault("log_to_driver", False)
        ray.init(**kw)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_shard_job)
        queue = list(jobs)
        inflight = []
        while queue or inflight:
            while queue and len(inflight) < max(1, workers):
                inflight.append(remote.remote(*queue.pop(0)))
            ready, inflight = ray.wait(inflight, num_returns=1)
            for ref in ready:
                record(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def _summary(kind: str, manifest: dict) -> dict:
    shards = manifest["shards"].values()
    out = {"scenes": sum(s["scene_count"] for s in shards), "bytes": sum(s["bytes"] for s in shards),
           "shard_seconds": round(sum(s.get("seconds", 0.0) for s in shards), 2)}
    keys = ("steps", "contact_steps", "left_table", "left_grid") if kind == "push" else (
        "poses", "successes", "by_handle", "at_time_limit", "collision_free", "found_success", "drops", "total_drops",
        "redraws")
    for k in keys:
        out[k] = sum(s.get(k, 0) for s in shards)
    return out


def summary_line(kind: str, summary: dict) -> str:
    """One line of a finished dataset's ``manifest["summary"]`` for the terminal."""
    g = summary.get
    if kind == "push":
        steps = g("steps", 0)
        return (f"  {g('scenes', 0)} scenes, {steps} steps, {g('contact_steps', 0)} in contact "
                f"({100.0 * g('contact_steps', 0) / max(steps, 1):.1f} %), {g('left_grid', 0)} episodes ended at the "
                f"grid edge, {g('left_table', 0)} off the table")
    poses = g("poses", 0)
    return (f"  {g('scenes', 0)} scenes, {poses} labelled poses: {g('successes', 0)} successes "
            f"({100.0 * g('successes', 0) / max(poses, 1):.1f} %), {g('by_handle', 0)} of them by the handle; "
            f"{g('at_time_limit', 0)} still moving at the time limit; {g('total_drops', 0)} drops, "
            f"{g('redraws', 0)} pairs redrawn")


# ---------------------------------------------------------------------------- recordings


def record_dataset(root, path, scene_count: int = 3, image_every: int = 1) -> None:
    """Write a rerun recording of the first ``scene_count`` scenes of a dataset.

    Shapes are rebuilt from the scene's own random stream (the first draws of
    its generator are the shape samples), so meshes match the stored SDFs.
    """
    from warp_sdf import sim, viz

    ds = storage.open_dataset(root, allow_partial=True)
    config = _config_from_dict(ds.kind, ds.config)
    tasks = {t.index: t for t in plan_shards(config)}
    rec = viz.new_recording(path, application_id=f"warp_sdf_datagen_{ds.kind}",
                            recording_id=f"{ds.manifest['id']}", config=ds.manifest["config"])
    count = 0
    for scene in ds.scenes():
        if count >= scene_count:
            break
        info = next(s for s in ds.shards if s.name == scene["shard"])
        rng = _scene_rngs(ds.seed, tasks[info.index])[scene["index"] - info.first_scene]
        prefix = f"{ds.kind}/{scene['split']}/scene_{scene['index']:05d}"
        if ds.kind == "push":
            shape = sim.sample_push_shape(rng)
            radius = float(scene["pusher_radius"])
            viz.record_push_episode(rec, prefix, scene, grid=config.grid(), object_mesh=shape.mesh(),
                                    pusher_radius=radius, image_every=image_every)
        else:
            mug, hook = sim.sample_mug(rng), sim.sample_hook(rng)
            viz.record_hang_scene(rec, prefix, mug.mesh(), hook.mesh(), scene["mug_pose"],
                                  success=scene["success"], collision_free=scene["collision_free"])
        count += 1
    rec.flush()


# ---------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    """Arguments of ``warp-sdf datagen push|hang``."""
    parser.add_argument("--config", choices=["small", "paper"], default="small", help="preset size")
    parser.add_argument("--seed", type=int, default=0, help="run seed")
    parser.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (spawn) or Ray tasks in flight")
    parser.add_argument("--ray", action="store_true", help="run shards as Ray tasks (pip install ray)")
    parser.add_argument("--max-shards", type=int, default=None, help="stop after this many new shards")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a recording of the first scenes")
    parser.add_argument("--rerun-scenes", type=int, default=3, help="scenes in the --rerun recording")
    parser.add_argument("--no-compress", action="store_true", help="store shards without deflate")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    if subcommand == "hang":
        parser.add_argument("--scenes", default=None, metavar="SPLIT=N[,SPLIT=N]",
                            help="scene counts of the splits to generate, replacing the preset's (e.g. eval=500, "
                                 "or train=200,test=50); recorded in the config")
    else:
        parser.add_argument("--scenes", default=None, metavar="N",
                            help="scene count, replacing the preset's; recorded in the config")


def parse_scenes(kind: str, text: str, preset_splits) -> dict:
    """The ``splits`` dict that ``--scenes TEXT`` asks for.

    Push: ``N`` (or ``train=N``). Hang: ``SPLIT=N[,SPLIT=N]``; only the named splits
    are generated, each one of the preset's split names.

    Raises:
        UsageError: a malformed value, an unknown split, a negative or all-zero count.
    """
    names = list(preset_splits)
    text = str(text).strip()
    out: dict[str, int] = {}
    if kind == "push" and "=" not in text:
        parts = [f"{names[0]}={text}"]
    else:
        parts = [p.strip() for p in text.split(",") if p.strip()]
    for part in parts:
        split, sep, count = part.partition("=")
        split = split.strip()
        if not sep or split not in names:
            want = "N" if kind == "push" else f"SPLIT=N[,SPLIT=N] with SPLIT in {names}"
            raise UsageError(f"--scenes {text!r}: expected {want}")
        try:
            n = int(count)
        except ValueError:
            raise UsageError(f"--scenes {text!r}: {count.strip()!r} is not a whole number of scenes") from None
        if n < 0:
            raise UsageError(f"--scenes {text!r}: a scene count must be >= 0, got {n}")
        if split in out:
            raise UsageError(f"--scenes {text!r}: split {split!r} given twice")
        out[split] = n
    if not out or sum(out.values()) == 0:
        raise UsageError(f"--scenes {text!r}: at least one scene is needed")
    return {k: out[k] for k in names if k in out}


def run(args) -> int:
    """Entry point of ``warp-sdf datagen push|hang``; returns the exit code."""
    kind = args.subcommand
    config = _config_for(kind, args.config)
    if getattr(args, "scenes", None) is not None:
        config = dataclasses.replace(config, splits=parse_scenes(kind, args.scenes, config.splits))
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UsageError("--ray needs ray: pip install 'warp-sdf[ray]'") from None
    res = generate(kind, config, args.seed, args.out, workers=args.workers, use_ray=args.ray,
                   max_shards=args.max_shards, compress=not args.no_compress, progress=not args.no_progress)
    ds_state = "complete" if res["complete"] else f"{res['pending']} shards pending (rerun to resume)"
    print(f"datagen {kind} ({args.config}, seed {args.seed}): {res['done']} shards in {res['seconds']:.1f} s; "
          f"{ds_state}; {res['root']}")
    if res["complete"]:
        print(summary_line(kind, storage.open_dataset(res["root"], verify="none").manifest.get("summary", {})))
    if args.rerun:
        record_dataset(args.out, args.rerun, scene_count=args.rerun_scenes)
        print(f"recording: {args.rerun}")
    return 0
