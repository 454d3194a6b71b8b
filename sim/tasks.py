"""The two tasks' fixed settings and frame rules, shared by data generation, checks, training and planning.

:class:`PushTask` and :class:`HangTask` hold what a dataset, a learned model, a
plan and a check of one task must agree on: the grid X_h, the control period,
friction, the table, the pusher's speed, the drop-test physics. The dataset
job configs (:class:`warp_sdf.sim.datagen.PushDatagenConfig`, ...) extend them
with the job's own fields, so every dataset manifest's ``config`` holds the task's
fields (read them back with ``Dataset.task``); ``warp-sdf check`` reads the
same objects (a plan file may carry a ``"task"`` object).

Hang frame rule (docs/datasets.md, "hang"). A hang scene stores the hook's SDF in
world coordinates on the scene grid X_h = [lo, hi] (centre ``c``) and the mug's
SDF in the mug's own frame on X_h shifted by ``-c`` (:func:`mug_body_grid`),
i.e. the mug observed at pose ``(c, I)``. The mug at a world pose
``q = (r, R)`` is rendered on X_h, node for node beside the hook, by the
same-grid transform with

* :func:`mug_grid_pose`: ``q' = (r - R c, R)`` on the scene grid itself,
  ``T(q')[sdf_mug](x) = sdf_mug(R^T (x - r) + c)``; or
* :func:`mug_centred_pose`: ``q'' = (r - c, R)`` on the centred grid
  ``[lo - c, hi - c]`` (the same nodes, shifted by ``-c``). Every scene of a
  task has the same centred grid, so a batch of scenes renders with one
  :class:`warp_sdf.Grid` in one :func:`warp_sdf.transform` call.

Both helpers take numpy arrays or torch tensors (differentiable in the pose)
with any leading batch dimensions.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from warp_sdf.sim.geometry import positive
from warp_sdf.sim.scenes import HangSceneConfig, PushSceneConfig

__all__ = [
    "PushTask",
    "HangTask",
    "task_from_config",
    "LEGACY_DEFAULTS",
    "mug_grid_pose",
    "mug_centred_pose",
    "mug_body_grid",
]


# ---------------------------------------------------------------------------- task settings


def _tuple_fields(cls, d: Mapping[str, Any]) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}


@dataclass(frozen=True)
class PushTask:
    """Planar pushing (paper sec. 7.2): what data, models, plans and checks share (units m, s).

    Attributes:
        grid_lo, grid_hi, grid_shape: the 2D grid X_h on which SDFs are sampled
            (paper: 140 x 140 over [-0.35, 0.35]^2, 5 mm nodes).
        dt: control period [s]: one pusher waypoint, one stored row, one model step.
        friction: Coulomb coefficient of table-object and pusher-object contacts.
        table_half_extent: the table is |x|, |y| <= this [m]; a data episode ends
            once the object's centre leaves it.
        pusher_speed: pusher speed along a push in the data [m/s]
            (``pusher_speed * dt`` per step). 0.21 m/s: 21 mm per 0.1 s step, so
            that the object moves about as far per step as the paper's data
            implies (identity baseline 10.7 mm RMSE in contact on 100 scenes,
            paper Table 2: 10.8 mm; docs/datasets.md).
    """

    grid_lo: tuple = (-0.35, -0.35)
    grid_hi: tuple = (0.35, 0.35)
    grid_shape: tuple = (140, 140)
    dt: float = PushSceneConfig.dt
    friction: float = PushSceneConfig.friction
    table_half_extent: float = 0.3
    pusher_speed: float = 0.21

    def __post_init__(self):
        if len(self.grid_lo) != 2 or len(self.grid_hi) != 2 or len(self.grid_shape) != 2:
            raise ValueError(f"a push task's grid is 2D, got grid_lo={self.grid_lo}, grid_hi={self.grid_hi}, "
                             f"grid_shape={self.grid_shape}")
        for name in ("dt", "table_half_extent", "pusher_speed"):
            positive(name, getattr(self, name))
        if not float(self.friction) >= 0:
            raise ValueError(f"friction must be >= 0, got {self.friction!r}")

    def grid(self):
        """X_h as a :class:`warp_sdf.Grid`."""
        import warp_sdf as ws

        return ws.Grid(self.grid_lo, self.grid_hi, self.grid_shape)

    @property
    def step_length(self) -> float:
        """Pusher travel per control step along a data push [m]."""
        return float(self.pusher_speed) * float(self.dt)

    def scene_config(self, **overrides) -> PushSceneConfig:
        """The Newton scene physics of this task (``dt``, ``friction``; the rest at its defaults)."""
        return PushSceneConfig(**{"dt": float(self.dt), "friction": float(self.friction), **overrides})

    def task(self) -> "PushTask":
        """The task fields alone (a job config that extends the task returns its task part)."""
        return PushTask(**{f.name: getattr(self, f.name) for f in dataclasses.fields(PushTask)})

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> "PushTask":
        """The task from a mapping holding its fields (a dataset's ``config``, a plan's ``"task"``);
        other keys are ignored, missing ones take their defaults."""
        return cls(**_tuple_fields(cls, d))


@dataclass(frozen=True)
class HangTask:
    """Mug hanging (paper sec. 7.1): the scene grid around the hook and the drop-test physics (units m, s).

    Attributes:
        grid_half_extent: half side of the cube X_h, centred on the hook's pose
            region (the box in which mug positions are drawn) [m].
        grid_shape: 3D node counts of X_h (paper: 48^3).
        pose_margin: the pose region is the bar's bounding box grown by this [m]
            (:meth:`warp_sdf.sim.HookShape.pose_region`).
        settle_time: time limit of a drop test [s]; rest_speed [m/s],
            rest_angular_speed [rad/s], rest_time [s]: a mug is at rest once both
            speeds stayed below these for ``rest_time``, and held when at rest on
            the hook; sim_dt, friction: the drop-test physics
            (:class:`warp_sdf.sim.scenes.HangSceneConfig`).
    """

    grid_half_extent: float = 0.16
    grid_shape: tuple = (48, 48, 48)
    pose_margin: float = 0.06
    settle_time: float = HangSceneConfig.settle_time
    rest_speed: float = HangSceneConfig.rest_speed
    rest_angular_speed: float = HangSceneConfig.rest_angular_speed
    rest_time: float = HangSceneConfig.rest_time
    sim_dt: float = HangSceneConfig.sim_dt
    friction: float = HangSceneConfig.friction

    def __post_init__(self):
        if len(self.grid_shape) != 3:
            raise ValueError(f"a hang task's grid is 3D, got grid_shape={self.grid_shape}")
        for name in ("grid_half_extent", "settle_time", "sim_dt"):
            positive(name, getattr(self, name))
        if not float(self.pose_margin) >= 0 or not float(self.friction) >= 0:
            raise ValueError(f"pose_margin and friction must be >= 0, got {self.pose_margin!r}, {self.friction!r}")

    def pose_region(self, hook) -> np.ndarray:
        """(2, 3) box in which mug positions are drawn for ``hook`` [m]."""
        return np.asarray(hook.pose_region(margin=float(self.pose_margin)), dtype=np.float64)

    def grid(self, hook):
        """The scene grid X_h of ``hook``: a cube of half side ``grid_half_extent`` centred on its pose region."""
        import warp_sdf as ws

        c = self.pose_region(hook).mean(axis=0)
        h = float(self.grid_half_extent)
        return ws.Grid(tuple(c - h), tuple(c + h), self.grid_shape)

    def scene_config(self, **overrides) -> HangSceneConfig:
        """The drop-test physics of this task."""
        return HangSceneConfig(**{"settle_time": float(self.settle_time), "rest_speed": float(self.rest_speed),
                                  "rest_angular_speed": float(self.rest_angular_speed),
                                  "rest_time": float(self.rest_time), "sim_dt": float(self.sim_dt),
                                  "friction": float(self.friction), **overrides})

    def task(self) -> "HangTask":
        """The task fields alone."""
        return HangTask(**{f.name: getattr(self, f.name) for f in dataclasses.fields(HangTask)})

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> "HangTask":
        """The task from a mapping holding its fields; other keys ignored, missing ones at their defaults."""
        return cls(**_tuple_fields(cls, d))


#: Values that a stored config without the key had: the rules before the key existed. A
#: hang config without ``rest_speed`` was labelled 1 s after release without a rest test.
LEGACY_DEFAULTS = {"push": {}, "hang": {"settle_time": 1.0, "rest_speed": 0.0}}


def task_from_config(kind: str, config: Mapping[str, Any]):
    """The :class:`PushTask` / :class:`HangTask` of a dataset's stored ``config``.

    Keys the config lacks take :data:`LEGACY_DEFAULTS` where the rule changed since
    (so an older dataset reads back the physics it was made with), else the defaults.
    """
    if kind not in ("push", "hang"):
        raise ValueError(f"kind must be 'push' or 'hang', got {kind!r}")
    cls = PushTask if kind == "push" else HangTask
    legacy = {k: v for k, v in LEGACY_DEFAULTS[kind].items() if k not in config}
    if kind == "hang" and "rest_speed" in config:
        legacy.pop("settle_time", None)
    return cls.from_mapping({**config, **legacy})


# ---------------------------------------------------------------------------- hang frame rule


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _split_pose(mug_pose, grid_lo, grid_hi):
    """(position (..., 3), unit quaternion (..., 4), quaternion as given, grid centre (..., 3), torch?)."""
    torch_in = any(_is_torch(v) for v in (mug_pose, grid_lo, grid_hi))
    if torch_in:
        import torch

        q = mug_pose if _is_torch(mug_pose) else torch.as_tensor(np.asarray(mug_pose))
        lo = torch.as_tensor(grid_lo, dtype=q.dtype, device=q.device)
        hi = torch.as_tensor(grid_hi, dtype=q.dtype, device=q.device)
        norm = torch.linalg.vector_norm(q[..., 3:], dim=-1, keepdim=True)
    else:
        q = np.asarray(mug_pose, dtype=np.result_type(np.asarray(mug_pose).dtype, np.float32))
        lo = np.asarray(grid_lo, dtype=q.dtype)
        hi = np.asarray(grid_hi, dtype=q.dtype)
        norm = np.linalg.norm(q[..., 3:], axis=-1, keepdims=True)
    if q.shape[-1:] != (7,):
        raise ValueError(f"mug_pose must be (..., 7) [x, y, z, qx, qy, qz, qw], got shape {tuple(q.shape)}")
    if lo.shape[-1:] != (3,) or hi.shape[-1:] != (3,):
        raise ValueError(f"grid_lo and grid_hi must be (..., 3) [m], got {tuple(lo.shape)} and {tuple(hi.shape)}")
    return q[..., :3], q[..., 3:] / norm, q[..., 3:], 0.5 * (lo + hi), torch_in


def _rotate(quat, v, torch_in: bool):
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (x, y, z, w)."""
    if torch_in:
        import torch

        u, w = quat[..., :3], quat[..., 3:]
        u, v = torch.broadcast_tensors(u, v)
        t = 2.0 * torch.linalg.cross(u, v, dim=-1)
        return v + w * t + torch.linalg.cross(u, t, dim=-1)
    u, w = quat[..., :3], quat[..., 3:]
    u, v = np.broadcast_arrays(u, v)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _pose(position, quat, torch_in: bool):
    """(..., 7) from a (..., 3) position and a (..., 4) quaternion, broadcasting their batch dimensions."""
    if torch_in:
        import torch

        shape = torch.broadcast_shapes(position.shape[:-1], quat.shape[:-1])
        return torch.cat([position.expand(*shape, 3), quat.expand(*shape, 4)], dim=-1)
    shape = np.broadcast_shapes(position.shape[:-1], quat.shape[:-1])
    return np.concatenate([np.broadcast_to(position, (*shape, 3)), np.broadcast_to(quat, (*shape, 4))], axis=-1)


def mug_grid_pose(mug_pose, grid_lo, grid_hi):
    """The pose that renders a stored ``sdf_mug`` at world pose ``mug_pose`` on its scene grid.

    ``T(q')[sdf_mug](x) = sdf_mug(R^T (x - r) + c)`` with ``q' = (r - R c, R)``,
    ``c = (grid_lo + grid_hi) / 2``: use it as ``ws.transform(sdf_mug,
    ws.Grid(grid_lo, grid_hi, shape), mug_grid_pose(q, grid_lo, grid_hi))``.

    Args:
        mug_pose: (..., 7) world pose of the mug's frame [x, y, z, qx, qy, qz, qw]
            (the quaternion need not be unit: it is normalised for ``R c`` as
            :func:`warp_sdf.transform` normalises it).
        grid_lo, grid_hi: (..., 3) the scene grid's corners [m] (``scene.grid_lo`` / ``grid_hi``).
    Returns:
        (..., 7) pose on the scene grid, same type (numpy or torch, differentiable
        in ``mug_pose``) and dtype as ``mug_pose``; the quaternion is passed through.
    """
    r, unit, quat, c, torch_in = _split_pose(mug_pose, grid_lo, grid_hi)
    return _pose(r - _rotate(unit, c, torch_in), quat, torch_in)


def mug_centred_pose(mug_pose, grid_lo, grid_hi):
    """The pose that renders a stored ``sdf_mug`` at ``mug_pose`` on the centred grid ``[lo - c, hi - c]``.

    ``q'' = (r - c, R)``. The centred grid (:func:`mug_body_grid`) is the same for
    every scene of a task, so one ``ws.transform`` call renders a batch of scenes;
    node ``i`` of the result is node ``i`` of the scene grid (where the hook's SDF
    is stored).

    Args:
        mug_pose: (..., 7) world pose of the mug's frame.
        grid_lo, grid_hi: (..., 3) the scene grid's corners [m].
    Returns:
        (..., 7) pose on the centred grid, numpy or torch like ``mug_pose``.
    """
    r, _, quat, c, torch_in = _split_pose(mug_pose, grid_lo, grid_hi)
    return _pose(r - c, quat, torch_in)


def mug_body_grid(grid_lo, grid_hi, shape) -> Any:
    """The centred grid ``[lo - c, hi - c]`` on which ``sdf_mug`` is stored (a :class:`warp_sdf.Grid`).

    Args:
        grid_lo, grid_hi: (3,) the scene grid's corners [m].
        shape: its node counts.
    """
    import warp_sdf as ws

    lo = np.asarray(grid_lo, np.float64)
    hi = np.asarray(grid_hi, np.float64)
    c = 0.5 * (lo + hi)
    return ws.Grid(tuple(lo - c), tuple(hi - c), tuple(int(v) for v in shape))
