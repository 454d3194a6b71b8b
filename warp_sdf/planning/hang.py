"""Planning mug hanging with the learned success model (paper sec. 5.2, 7.1).

Given a mug and a hook, find a mug pose ``q in SE(3)`` with

    H_hang(T(q)[phi_mug], phi_hook) <= h_threshold   and   H_coll(T(q)[phi_mug], phi_hook) <= coll_tol

inside the pose region X, then verify it by dropping the mug in Newton
(:func:`warp_sdf.sim.check.check_hang_plan`: collision-free start, at rest on the hook).

**Problem.** One problem per restart (up to 20 initial poses in X: the paper's restarts),
all solved as one batch by the pushing planner's solver (:func:`warp_sdf.planning.solver.solve`, the
augmented Lagrangian with its Levenberg-Marquardt inner loop). The decision variable of
restart b is ``x = (r, w)``: the position ``r`` [m] and a rotation vector ``w`` [rad]
applied to the restart's initial orientation, ``R = R0_b exp(w)`` (no singularity near
the start). Residuals, all inequalities ``g <= 0`` scaled to be O(1):

* ``(H_hang - target) / h_threshold`` with ``target = margin * h_threshold`` (aim
  well below the model's threshold: p >= 0.98 by default, so that the found pose is
  deep in the predicted success region, not on its boundary);
* ``H_coll / coll_tol - coll_margin`` (``ws.collision`` of the posed mug and hook SDFs,
  eq. 7);
* ``(lo - r) / s``, ``(r - hi) / s``: the position stays inside X.

The mug is rendered once per evaluation with ``ws.transform`` (the frame rule of
:mod:`warp_sdf.sim.tasks`) and feeds both H_hang (the 3D CNN) and H_coll, so one
forward pass and two backward passes (one through the network) per iteration give
``d / dq`` of every restart. There is no cost term: any pose that satisfies the
constraints is a solution.

**Initial poses** (the sampling in "optimisation + sampling"): ``presample`` uniform poses
(positions uniform in X, orientations uniform on SO(3)) are scored with forward passes
only and the ``restarts`` best start the optimiser; ``presample = 0`` starts from
``restarts`` uniform poses (the paper's "optimisation only" row is one such start).
With ``starts="handle"`` (procedural mugs and hooks) the presampled poses are drawn around
the handle instead (:func:`handle_poses`): the hook's bar through the handle's hole, in
random roll about the bar, so that the optimiser starts where a mug hangs by the handle;
``mixed`` draws half of each and starts half the restarts from each, and with
``prefer_handle`` the plan is a found restart that threads the handle where one does.
``auto`` (the commands' default) is ``mixed`` with ``prefer_handle`` on procedural scenes and
``uniform`` on meshes (their handle is not known).

**Stopping rule.** A restart stops as soon as an accepted step makes it feasible
(``stop_when_feasible``): it is *found* when H_hang <= h_threshold and
H_coll <= coll_tol at that pose; the others run ``outer_iterations`` outer
iterations of at most ``inner_iterations`` trial steps. The solve stops when
``enough_found`` restarts are found (0: run all). The plan is the found pose with the
least H_hang (the most confident), else the least violating pose (verdict
"infeasible", still executed so the drop test tells what it does). With a *judge* (a second
success model, ``judge=``), the found pose the judge rates most likely to hang instead.

**Sampling** (the paper's baseline and the other Table 1 rows): :func:`sample_hang`
draws uniform poses in X in batches and stops at the first with H_hang <= kappa and
H_coll <= coll_tol, within a budget of model evaluations.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

import warp_sdf as ws
from warp_sdf.errors import UsageError

__all__ = [
    "HangScene",
    "HangModel",
    "HangPlanConfig",
    "HangPlan",
    "make_hang_scene",
    "sample_hang_scene",
    "hang_scene_from_dataset",
    "load_mesh",
    "load_hang_scene",
    "mesh_pose_region",
    "load_hang_model_for_planning",
    "plan_hang",
    "sample_hang",
    "random_poses",
    "handle_poses",
    "handle_starts_possible",
    "pose_from_x",
]

#: H_coll's sigmoid slope, in units of 1 / grid spacing (``ws.collision``'s own default is 4):
#: twice as sharp separates collision-free from colliding starts far better on the paper's
#: 48^3 grid (measured on 400 stored drops of the paper-config data, see COLL_TOL).
COLL_SHARPNESS = 8.0
#: default H_coll tolerance [m^3]: 0.01 cm^3 of sigmoid-smoothed overlap at COLL_SHARPNESS.
#: Measured on 400 stored drops (20 scenes of hang_s0_375): 95 % of the starts the drop test
#: found collision-free are below it and none of the colliding ones (at slope 4 / spacing and
#: 0.2 cm^3, 5 of 11 planned poses started in collision in Newton).
COLL_TOL = 0.01e-6


# ---------------------------------------------------------------------------- scenes


@dataclass
class HangScene:
    """One hanging problem: a mug, a hook, the pose region X and the scene grid X_h.

    Attributes:
        mug: :class:`warp_sdf.sim.MugShape` or a trimesh mesh in the mug's own frame [m].
        hook: :class:`warp_sdf.sim.HookShape` or a trimesh mesh in world coordinates
            (post axis through the origin, ground z = 0, bar towards +x) [m].
        region: ``(2, 3)`` box X in which mug positions are sought [m].
        grid: the scene grid X_h (48^3 cube on X's centre for the paper's task).
        sdf_mug: the mug's body-frame SDF on :func:`~warp_sdf.sim.tasks.mug_body_grid`.
        sdf_hook: the hook's SDF on ``grid``.
        task: the :class:`~warp_sdf.sim.tasks.HangTask` (grid size, drop-test physics).
        source: where the scene came from (seed/index, files, dataset split/index).
    """

    mug: Any
    hook: Any
    region: np.ndarray
    grid: ws.Grid
    sdf_mug: torch.Tensor
    sdf_hook: torch.Tensor
    task: Any
    source: dict = field(default_factory=dict)
    _on_device: dict = field(default_factory=dict, repr=False, compare=False)

    def fields_on(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sdf_mug, sdf_hook)`` on ``device`` (copied once per device, then cached)."""
        device = torch.device(device)
        if device == self.sdf_mug.device:
            return self.sdf_mug, self.sdf_hook
        key = str(device)
        if key not in self._on_device:
            self._on_device[key] = (self.sdf_mug.to(device), self.sdf_hook.to(device))
        return self._on_device[key]

    @property
    def centred_grid(self) -> ws.Grid:
        from warp_sdf.sim.tasks import mug_body_grid

        return mug_body_grid(self.grid.lo, self.grid.hi, self.grid.shape)

    def mesh_of(self, which: str):
        obj = self.mug if which == "mug" else self.hook
        return obj.mesh() if hasattr(obj, "mesh") else obj

    def to_json(self) -> dict:
        """Where the scene came from, X, X_h, and the mug / hook specs (shape parameters or mesh files)."""

        def spec(name, obj):
            given = self.source.get(f"{name}_spec")
            if given is not None:
                return given
            return obj.to_dict() if hasattr(obj, "to_dict") else {"mesh": None}

        return {"source": {k: v for k, v in self.source.items() if not k.endswith("_spec")},
                "region": np.asarray(self.region).tolist(),
                "grid": {"lo": list(self.grid.lo), "hi": list(self.grid.hi), "shape": list(self.grid.shape)},
                "mug": spec("mug", self.mug), "hook": spec("hook", self.hook)}


def mesh_pose_region(hook_mesh, margin: float = 0.06, post_clearance: float = 0.02) -> np.ndarray:
    """The pose region X of a hook mesh, placed as for the procedural hooks.

    A procedural hook's X is its bar's bounding box grown by ``margin``, cut at the
    post's surface (:meth:`warp_sdf.sim.HookShape.pose_region`). For a mesh in the hooks'
    frame (post axis = z axis through the origin, bar towards +x) the bar is the part of
    the surface with ``x > post_clearance``; X is the box of those vertices grown by
    ``margin``, with ``x >= post_clearance``.
    """
    v = np.asarray(hook_mesh.vertices, dtype=np.float64)
    bar = v[v[:, 0] > post_clearance]
    if len(bar) == 0:
        raise UsageError(f"the hook mesh has no part at x > {post_clearance} m: a hook mesh must have its post on "
                         "the z axis and its bar towards +x (README, 'Hanging a mesh'); give --region otherwise")
    lo, hi = bar.min(0) - margin, bar.max(0) + margin
    lo[0] = max(lo[0], post_clearance)
    return np.stack([lo, hi])


def load_mesh(path, what: str):
    """A trimesh mesh from OBJ / STL / PLY / ..., in metres; clear errors for what is not a usable mesh."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{what} mesh {p}: no such file")
    try:
        m = trimesh.load(str(p), force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds for a foreign file
        raise UsageError(f"{what} mesh {p}: not a mesh trimesh can read ({type(e).__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0 or len(m.vertices) < 4:
        raise UsageError(f"{what} mesh {p}: empty (no faces)")
    if not np.all(np.isfinite(m.vertices)):
        raise UsageError(f"{what} mesh {p}: vertices are not finite")
    return m


def _extent(obj) -> np.ndarray:
    if hasattr(obj, "bounds") and not callable(obj.bounds):
        b = np.asarray(obj.bounds)
    else:
        b = np.asarray(obj.mesh().bounds)
    return b[1] - b[0]


def make_hang_scene(mug, hook, *, task=None, region=None, source: dict | None = None,
                    device: str | None = None) -> HangScene:
    """A :class:`HangScene` from shapes or meshes (SDFs computed here with ``ws.sdf_mesh``).

    Args:
        mug: MugShape or trimesh (mug frame). hook: HookShape or trimesh (world frame).
        task: :class:`~warp_sdf.sim.tasks.HangTask` (default: the paper's).
        region: ``(2, 3)`` X [m]; default: the hook's (``HookShape.pose_region`` or
            :func:`mesh_pose_region`).
    Raises:
        UsageError: a mug larger than the grid, a region outside the grid or empty.
    """
    from warp_sdf.sim.tasks import HangTask, mug_body_grid

    task = task or HangTask()
    if region is None:
        region = task.pose_region(hook) if hasattr(hook, "pose_region") else \
            mesh_pose_region(hook, margin=float(task.pose_margin))
    region = np.asarray(region, dtype=np.float64)
    if region.shape != (2, 3) or not np.all(np.isfinite(region)) or np.any(region[1] <= region[0]):
        raise UsageError(f"the pose region must be [[x0, y0, z0], [x1, y1, z1]] with x1 > x0 etc., got {region.tolist()}")
    h = float(task.grid_half_extent)
    c = region.mean(axis=0)
    if np.any(region[1] - region[0] > 2 * h):
        raise UsageError(f"the pose region {np.round(region, 3).tolist()} is larger than the {2 * h:.2f} m grid X_h")
    grid = ws.Grid(tuple(c - h), tuple(c + h), tuple(task.grid_shape))
    ext = _extent(mug)
    if float(np.max(ext)) > h:  # the mug must fit in the grid with room to move around the hook
        raise UsageError(f"the mug is {np.round(ext, 3).tolist()} m across, far larger than the pose region's grid "
                         f"({2 * h:.2f} m cube); give a mesh in metres")
    body = mug_body_grid(grid.lo, grid.hi, grid.shape)
    sdf_mug = (mug.sdf(body, device=device) if hasattr(mug, "sdf") else ws.sdf_mesh(body, mug, device=device))
    sdf_hook = (hook.sdf(grid, device=device) if hasattr(hook, "sdf") else ws.sdf_mesh(grid, hook, device=device))
    if not bool((sdf_hook < 0).any()):
        raise UsageError("no part of the hook lies inside the grid X_h around its pose region")
    return HangScene(mug=mug, hook=hook, region=region, grid=grid, sdf_mug=sdf_mug.float(), sdf_hook=sdf_hook.float(),
                     task=task, source=dict(source or {}))


def sample_hang_scene(seed: int, index: int = 0, *, task=None) -> HangScene:
    """Scene ``index`` of the generated stream ``seed``: a procedural mug and hook.

    The stream is its own (``SeedSequence(seed, spawn_key=(0x4A6, index))``), disjoint
    from the datagen's shard streams, so evaluation scenes from a seed never used for
    training are new pairs.
    """
    from warp_sdf import sim

    if int(index) < 0:
        raise UsageError(f"--index must be >= 0, got {index}")
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x4A6, int(index))))
    mug, hook = sim.sample_mug(rng), sim.sample_hook(rng)
    return make_hang_scene(mug, hook, task=task, source={"seed": int(seed), "index": int(index),
                                                         "mug_spec": mug.to_dict(), "hook_spec": hook.to_dict()})


def hang_scene_from_dataset(ds, split: str, row: int) -> HangScene:
    """Scene ``row`` of a hang dataset's ``split``, with its stored SDFs and grid."""
    from warp_sdf.sim.shapes import HookShape, MugShape

    if split not in ds.splits:
        raise UsageError(f"{ds.root}: no split {split!r} (it has {ds.splits})")
    info = next((s for s in ds.shards if s.split == split and s.first_scene <= int(row) < s.first_scene + s.scene_count),
                None)
    if info is None:
        raise UsageError(f"{ds.root}: split {split!r} has {ds.scene_count(split)} scenes, asked for scene {row}")
    keys = [k for k in ds.shard_keys(info) if k.startswith(("scene.mug.", "scene.hook.", "scene.grid_", "scene.sdf_"))]
    arrays = ds.arrays(info, keys)
    i = int(row) - info.first_scene

    def col(k):
        return arrays[k][i]

    mug = MugShape(**{k[10:]: float(col(k)) for k in keys if k.startswith("scene.mug.")})
    hook = HookShape(**{k[11:]: (str(col(k)) if k == "scene.hook.family" else float(col(k)))
                        for k in keys if k.startswith("scene.hook.")})
    task = ds.task
    lo, hi = np.asarray(col("scene.grid_lo"), np.float64), np.asarray(col("scene.grid_hi"), np.float64)
    grid = ws.Grid(tuple(lo), tuple(hi), tuple(task.grid_shape))
    return HangScene(mug=mug, hook=hook, region=task.pose_region(hook), grid=grid,
                     sdf_mug=torch.as_tensor(np.asarray(col("scene.sdf_mug"), np.float32)),
                     sdf_hook=torch.as_tensor(np.asarray(col("scene.sdf_hook"), np.float32)), task=task,
                     source={"data": str(ds.root), "split": split, "index": int(row), "mug_spec": mug.to_dict(),
                             "hook_spec": hook.to_dict()})


def load_hang_scene(path, task=None) -> HangScene:
    """A scene file: ``{"mug": {MugShape params} | {"seed": S} | {"mesh": FILE},
    "hook": {HookShape params} | {"seed": S} | {"mesh": FILE}, "region": [[..], [..]] (optional)}``.

    Mesh paths are relative to the scene file.
    """
    import json

    from warp_sdf import sim

    p = Path(path)
    try:
        spec = json.loads(p.read_text())
    except FileNotFoundError:
        raise UsageError(f"{p}: no such scene file") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(spec, dict) or "mug" not in spec or "hook" not in spec:
        raise UsageError(f"{p}: a hang scene needs 'mug' and 'hook' objects")

    def part(name, cls, sampler):
        s = spec[name]
        if not isinstance(s, dict):
            raise UsageError(f"{p}: '{name}' must be an object")
        if "mesh" in s:
            return load_mesh(p.parent / s["mesh"], name)
        try:
            return sampler(int(s["seed"])) if "seed" in s else cls(**s)
        except (TypeError, ValueError) as e:
            raise UsageError(f"{p}: bad '{name}': {e}") from None

    mug = part("mug", sim.MugShape, sim.sample_mug)
    hook = part("hook", sim.HookShape, sim.sample_hook)
    return make_hang_scene(mug, hook, task=task, region=spec.get("region"),
                           source={"scene": str(p), "mug_spec": spec["mug"], "hook_spec": spec["hook"]})


# ---------------------------------------------------------------------------- the model


class HangModel:
    """A hang checkpoint (``warp-sdf train hang``) as the planner's success model.

    Attributes:
        model: the torch module (eval mode, frozen). spec: its ``model_spec``.
        representation: ``sdf``, ``occupancy`` or ``pointcloud``.
        h_threshold: H_hang at which success is predicted (``-log threshold``).
        evaluations: samples evaluated so far.
    """

    def __init__(self, model: torch.nn.Module, spec: dict, meta: dict | None = None, path: str | None = None):
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.spec, self.meta, self.path = dict(spec), dict(meta or {}), path
        # the checkpoint's spec names the input: "sdf" (the SDF and occupancy CNNs take SDFs) or "points"
        self.representation = "pointcloud" if spec.get("representation") == "points" or \
            spec.get("kind") == "pointcloud" else "sdf"
        self.h_threshold = float(spec.get("h_threshold", math.log(2.0)))
        self.device = next(iter(self.model.parameters()), torch.zeros(())).device
        self.evaluations = 0
        self._points: dict = {}

    def describe(self) -> str:
        params = sum(p.numel() for p in self.model.parameters())
        return (f"{self.spec.get('kind')} hang model {Path(self.path).name if self.path else ''} ({params:,} "
                f"parameters, label {self.spec.get('label', 'success')}, threshold p >= "
                f"{math.exp(-self.h_threshold):.2f})").replace("  ", " ")

    def check_grid(self, scene: HangScene) -> None:
        g = self.spec.get("grid") or {}
        shape = tuple(g.get("shape") or ())
        h = float(g.get("half_extent", 0.0))
        side = float(scene.grid.hi[0] - scene.grid.lo[0])
        if shape and (shape != tuple(scene.grid.shape) or abs(2 * h - side) > 1e-5):
            raise UsageError(f"the hang model was trained on a {shape} grid of half side {h} m; the scene's grid is "
                             f"{tuple(scene.grid.shape)} of half side {side / 2:.4f} m")

    def energy(self, scene: HangScene, q: torch.Tensor, mug_sdf: torch.Tensor | None = None) -> torch.Tensor:
        """``(B,)`` H_hang at mug poses ``q`` (differentiable for the SDF model), on ``q``'s device.

        The network runs on the model's device (``q`` and a given ``mug_sdf`` are moved there).
        """
        from warp_sdf.training import hang as th

        self.evaluations += int(q.shape[0])
        dtype = next(iter(self.model.parameters()), torch.zeros((), dtype=torch.float32)).dtype
        qd = q.to(self.device)
        if self.representation == "pointcloud":
            mug_pts, hook_pts = self.points(scene)
            h = th.h_hang_points(self.model, qd.to(dtype), mug_pts.to(self.device, dtype),
                                 hook_pts.to(self.device, dtype), scene.grid)
            return h.to(q.device, q.dtype)
        B = q.shape[0]
        if mug_sdf is None:
            mug_sdf = _render(scene, qd)
        _, hook = scene.fields_on(self.device)
        logit = self.model({"mug_sdf": mug_sdf.to(self.device, dtype), "hook_sdf": hook.to(dtype).expand(B, *scene.grid.shape)})
        return th.energy(logit).to(q.device, q.dtype)

    def points(self, scene: HangScene):
        """Surface points of the scene's mug (body) and hook (inside X_h) for a point-cloud model."""
        key = id(scene)
        if key not in self._points:
            import trimesh

            k = int(self.spec.get("point_count", 256))
            rng = np.random.default_rng(0x90C)
            pm, _ = trimesh.sample.sample_surface(scene.mesh_of("mug"), k, seed=rng)
            lo, hi = np.asarray(scene.grid.lo), np.asarray(scene.grid.hi)
            kept = np.zeros((0, 3))
            for _ in range(8):
                ph, _ = trimesh.sample.sample_surface(scene.mesh_of("hook"), 4 * k, seed=rng)
                kept = np.concatenate([kept, ph[np.all((ph >= lo) & (ph <= hi), axis=1)]])
                if len(kept) >= k:
                    break
            if len(kept) < k:
                kept = kept[rng.integers(0, len(kept), k)]
            self._points[key] = (torch.as_tensor(pm, dtype=torch.float32), torch.as_tensor(kept[:k], dtype=torch.float32))
        return self._points[key]


#: the shipped hang checkpoints by name: ``plan`` (the planner's default: the plain-SDF-input model
#: fine-tuned on the planner's own drop-tested poses, ``train hang --mined``; it plans better than the
#: truncated-input one although it ranks the dataset's poses worse, docs/results.md Table 1) and
#: ``sdf`` (the best classifier, `warp-sdf eval hang`'s default)
SHIPPED_HANG = {"plan": "hang_plan.pt", "default": "hang_plan.pt", "sdf": "hang_sdf.pt"}


def load_hang_model_for_planning(name_or_path: str | None = None, device: str = "cpu") -> HangModel:
    """A hang checkpoint by path, or a shipped one by name (:data:`SHIPPED_HANG`; None: ``plan``)."""
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training import hang as th

    if name_or_path is None or name_or_path in SHIPPED_HANG:
        import warp_sdf.training as _t

        path = Path(_t.__file__).resolve().parent / "checkpoints" / SHIPPED_HANG[name_or_path or "plan"]
        if not path.exists():
            raise UsageError(f"no shipped hang checkpoint at {path}; train one (`warp-sdf train hang`) and pass "
                             "--model RUN/model.pt")
    else:
        path = Path(name_or_path)
        if path.is_dir():
            path = path / "model.pt" if (path / "model.pt").exists() else path / "best.pt"
    try:
        ck = ckpt.load_checkpoint(path, job="hang")
    except ckpt.CheckpointError as e:
        raise UsageError(str(e)) from None
    try:
        model, spec = th.load_hang_model(ck, device=device)
    except ckpt.CheckpointError as e:
        raise UsageError(str(e)) from None
    return HangModel(model, spec, meta=ck.meta, path=str(path))


# ---------------------------------------------------------------------------- poses


def pose_from_x(x: torch.Tensor, q0: torch.Tensor) -> torch.Tensor:
    """``(B, 7)`` poses from ``x = (r, w)`` ``(B, 6)`` and initial unit quaternions ``q0`` ``(B, 4)``."""
    from warp_sdf.planning.problem import _quat_exp, _quat_mul

    return torch.cat([x[:, :3], _quat_mul(q0, _quat_exp(x[:, 3:]))], dim=1)


def random_poses(rng: np.random.Generator, n: int, region: np.ndarray, grid: ws.Grid) -> np.ndarray:
    """``(n, 7)`` poses: positions uniform in X (within the grid), orientations uniform on SO(3)."""
    from warp_sdf.sim.datagen import _uniform_quaternions

    lo = np.maximum(region[0], grid.lo)
    hi = np.minimum(region[1], grid.hi)
    return np.concatenate([rng.uniform(lo, hi, size=(n, 3)), _uniform_quaternions(rng, n)], axis=1)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The least rotation matrix taking unit vector ``a`` to unit vector ``b`` (3,)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half a turn about any axis normal to a
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        return 2 * np.outer(n, n) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def handle_starts_possible(scene: "HangScene") -> bool:
    """Whether :func:`handle_poses` can place starts: a procedural mug (its handle known) and hook (its bar)."""
    needed = ("body_radius", "handle_center", "handle_arc_radius", "handle_tube_radius", "handle_height")
    return all(hasattr(scene.mug, a) for a in needed) and hasattr(scene.hook, "bar_polyline")


def handle_poses(rng: np.random.Generator, n: int, scene: "HangScene", *, along=(0.35, 0.95),
                 jitter: float = 0.003, tilt: float = 0.15) -> np.ndarray:
    """``(n, 7)`` mug poses with the hook's bar through the handle's hole.

    The hole's centre (mid-way between the body's outer wall and the arc's inner edge, at
    the handle's height; the handle's loop lies in the mug's xz-plane, so the hole's axis
    is the mug's y) is put on a point of the bar's centre line at a uniform fraction
    ``along`` of its length from the post, the hole's axis along the bar's direction there
    (either way round), in uniform roll about the bar, then tilted by up to ``tilt`` rad and
    moved by ``jitter`` m (Gaussian, per axis). Poses whose position is outside X are
    redrawn (up to 20 rounds; then kept, the solver's bounds take them in).

    Needs a procedural mug (:class:`~warp_sdf.sim.MugShape`) and hook (:class:`~warp_sdf.sim.HookShape`):
    a mesh has no handle and bar the planner knows of.
    """
    from scipy.spatial.transform import Rotation

    mug, hook = scene.mug, scene.hook
    if not handle_starts_possible(scene):
        raise UsageError("starts at the handle need a procedural mug and hook (their handle and bar are known); "
                         "for a mesh, use the uniform starts")
    c = mug.handle_center
    inner_edge = c[0] + mug.handle_arc_radius - mug.handle_tube_radius
    hole = np.array([0.5 * (mug.body_radius + inner_edge), 0.0, mug.handle_height])
    bar = hook.bar_polyline()
    seg = np.diff(bar, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    out = np.empty((0, 7))
    for _ in range(20):
        m = 2 * n
        s = rng.uniform(along[0], along[1], m) * cum[-1]
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        t = (s - cum[k]) / seg_len[k]
        point = bar[k] + t[:, None] * seg[k]
        d = seg[k] / seg_len[k][:, None]
        sign = rng.choice([-1.0, 1.0], m)
        roll = rng.uniform(0, 2 * np.pi, m)
        tilt_vec = rng.normal(size=(m, 3))
        tilt_vec *= (rng.uniform(0, tilt, m) / np.linalg.norm(tilt_vec, axis=1))[:, None]
        poses = np.empty((m, 7))
        for i in range(m):
            r0 = _rotation_taking(np.array([0.0, 1.0, 0.0]), sign[i] * d[i])
            rot = Rotation.from_rotvec(tilt_vec[i]) * Rotation.from_rotvec(roll[i] * d[i]) * Rotation.from_matrix(r0)
            poses[i, :3] = point[i] - rot.apply(hole) + rng.normal(0, jitter, 3)
            poses[i, 3:] = rot.as_quat()  # (x, y, z, w), the poses' convention
        inside = np.all((poses[:, :3] >= scene.region[0]) & (poses[:, :3] <= scene.region[1]), axis=1)
        out = np.concatenate([out, poses[inside]])
        if len(out) >= n:
            return out[:n]
        last = poses[~inside]
    return np.concatenate([out, last])[:n]


# ---------------------------------------------------------------------------- the planner


#: where the optimiser's starts are drawn (HangPlanConfig.starts)
STARTS = ("auto", "uniform", "handle", "mixed")


@dataclass
class HangPlanConfig:
    """Settings of :func:`plan_hang` (the method is in the module docstring).

    Attributes:
        restarts: initial poses (problems solved as one batch).
        presample: uniform poses scored first (forward passes only, no gradient); the
            ``restarts`` best of them (least H_hang + H_coll violation) start the optimiser
            (0: the restarts are uniform poses themselves). This is the "sampling" of the
            paper's "optimisation + sampling" row; its evaluations count in the budget.
        outer_iterations, inner_iterations: the solver's caps per restart.
        margin: the H_hang target is ``margin * h_threshold`` (< 1: aim past the threshold;
            0.03 of -log 0.5 is p >= 0.98). Measured with the shipped model on 10 unseen-seed
            scenes: at p >= 0.90 (margin 0.15) the optimised poses stopped on that boundary and
            1 of 10 chosen poses hung; at margin 0.03 (and presample 400) 9 of 10 did.
        coll_margin: likewise the H_coll target is ``coll_margin * coll_tol`` (1: the
            tolerance itself; measured, 0.5 pushed the mug away from the hook and none of 30
            optimised poses hung, against 5 of 30 at 1.0: a mug hangs from close to the bar).
        coll_tol: H_coll tolerance [m^3].
        sharpness: the collision sigmoid's slope [1/m] (None: ``COLL_SHARPNESS / spacing``).
        enough_found: stop the whole solve once this many restarts are found (0: never).
        seed: the initial poses' random stream.
        starts: where the presampled (or, without presampling, the initial) poses are drawn:
            ``uniform`` (positions uniform in X, orientations on SO(3)), ``handle``
            (:func:`handle_poses`: the bar through the handle's hole; procedural scenes only),
            ``mixed`` (half the presample and half the restarts from each; procedural scenes), or
            ``auto`` (the commands' default): ``mixed`` with ``prefer_handle`` where the scene's mug
            and hook are procedural, else ``uniform``.
        prefer_handle: among the found restarts, choose the most confident one that threads the
            handle (the data's ``handle_threaded`` test at its final pose; procedural scenes),
            if any; else the most confident found one.
        max_step: the solver's trust region per step: 1 cm and ``rot_scale`` rad per unit.
        rot_scale: the rotation coordinates' scale [rad].
    """

    restarts: int = 20
    presample: int = 400
    outer_iterations: int = 6
    inner_iterations: int = 6
    margin: float = 0.03
    coll_margin: float = 1.0
    coll_tol: float = COLL_TOL
    sharpness: float | None = None
    enough_found: int = 0
    seed: int = 0
    starts: str = "uniform"
    prefer_handle: bool = False
    max_step: float = 1.0
    pos_scale: float = 0.01
    rot_scale: float = 0.2

    def __post_init__(self):
        if self.restarts < 1:
            raise ValueError(f"restarts must be >= 1, got {self.restarts}")
        if not 0 < self.margin <= 1:
            raise ValueError(f"margin must be in (0, 1], got {self.margin}")
        if not self.coll_tol > 0:
            raise ValueError(f"coll_tol must be > 0, got {self.coll_tol}")
        if self.starts not in STARTS:
            raise ValueError(f"starts must be one of {STARTS}, got {self.starts!r}")


@dataclass
class HangPlan:
    """Result of :func:`plan_hang` / :func:`sample_hang`.

    Attributes:
        pose: ``(7,)`` the chosen mug pose [x, y, z, qx, qy, qz, qw].
        found: whether the chosen pose meets both thresholds (the planner's verdict).
        h_hang, h_coll: its values [nats], [m^3]; thresholds h_threshold, coll_tol.
        restart: index of the chosen restart (or sample).
        poses, initial_poses: ``(R, 7)`` every restart's final and initial pose.
        restart_h_hang, restart_h_coll, restart_found: ``(R,)`` per restart.
        evaluations: model evaluations (samples); seconds: planning wall time.
        method: ``optimisation``, ``sampling``.
        history: per outer iteration (best H_hang, found count).
        judge_h_hang: the judge's H_hang of each found restart (in restart order), if a judge chose.
    """

    pose: np.ndarray
    found: bool
    h_hang: float
    h_coll: float
    h_threshold: float
    coll_tol: float
    restart: int
    poses: np.ndarray
    initial_poses: np.ndarray
    restart_h_hang: np.ndarray
    restart_h_coll: np.ndarray
    restart_found: np.ndarray
    evaluations: int
    seconds: float
    method: str
    history: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    judge_h_hang: np.ndarray | None = None

    @property
    def verdict(self) -> str:
        return "found" if self.found else "infeasible"

    def to_json(self) -> dict:
        return {"verdict": self.verdict, "method": self.method, "pose": self.pose.tolist(), "found": bool(self.found),
                "h_hang": float(self.h_hang), "h_coll": float(self.h_coll), "h_threshold": self.h_threshold,
                "coll_tol": self.coll_tol, "restart": int(self.restart),
                "restarts_found": int(np.sum(self.restart_found)), "restarts": int(len(self.poses)),
                "evaluations": int(self.evaluations), "seconds": float(self.seconds),
                "poses": self.poses.tolist(), "initial_poses": self.initial_poses.tolist(),
                "restart_h_hang": self.restart_h_hang.tolist(), "restart_h_coll": self.restart_h_coll.tolist(),
                "history": self.history, "timing": self.timing,
                **({} if self.judge_h_hang is None else {"judge_h_hang": self.judge_h_hang.tolist()})}


def _coll(scene: HangScene, mug: torch.Tensor, sharpness) -> torch.Tensor:
    hook = scene.fields_on(mug.device)[1].to(mug.dtype).expand_as(mug)
    a = COLL_SHARPNESS / min(scene.grid.spacing) if sharpness is None else float(sharpness)
    return ws.collision(mug, hook, scene.centred_grid, sharpness=a)


def _render(scene: HangScene, q: torch.Tensor) -> torch.Tensor:
    from warp_sdf.training.hang import render_mug

    sdf_mug = scene.fields_on(q.device)[0]
    return render_mug(sdf_mug.to(q.dtype).expand(q.shape[0], *scene.grid.shape), q, scene.grid.lo,
                      scene.grid.hi, scene.grid.shape)


def evaluate_poses(scene: HangScene, model: HangModel, q: torch.Tensor, sharpness=None,
                   batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """``(H_hang, H_coll)`` ``(N,)`` at mug poses ``q`` ``(N, 7)``, no gradient, in batches on the model's device."""
    hs, cs = [], []
    with torch.no_grad():
        for k in range(0, q.shape[0], batch):
            qb = q[k:k + batch].to(model.device)
            mug = _render(scene, qb.float())
            hs.append(model.energy(scene, qb, None if model.representation == "pointcloud" else mug).cpu())
            cs.append(_coll(scene, mug, sharpness).cpu())
    return torch.cat(hs).double().numpy(), torch.cat(cs).double().numpy()


def _in_region(scene: HangScene, poses: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    r = poses[:, :3]
    return np.all((r >= scene.region[0] - tol) & (r <= scene.region[1] + tol), axis=1)


def _choose(h, c, inside, h_thr, coll_tol, prefer=None) -> tuple[int, np.ndarray]:
    found = (h <= h_thr) & (c <= coll_tol) & inside
    viol = np.maximum(np.maximum(h / h_thr - 1, c / coll_tol - 1), 0) + (~inside)
    if found.any():
        pick = found & prefer if prefer is not None and (found & prefer).any() else found
        idx = np.flatnonzero(pick)
        return int(idx[np.argmin(h[idx])]), found
    return int(np.argmin(viol + 1e-6 * h)), found


def plan_hang(scene: HangScene, model: HangModel, config: HangPlanConfig | None = None, *,
              initial_poses: np.ndarray | None = None,
              progress: Callable[[dict], None] | None = None, judge: HangModel | None = None) -> HangPlan:
    """Optimise the mug pose from ``config.restarts`` random starts as one batch (module docstring).

    Args:
        scene: the :class:`HangScene`. model: an SDF (or occupancy) :class:`HangModel`.
        initial_poses: ``(R, 7)`` starts instead of random ones.
        progress: called with the solver's progress dicts (plus ``found``).
        judge: a second success model that chooses among the found restarts (the one it rates
            most likely to hang; forward passes only) instead of ``model``'s least H_hang. The
            optimised model's landscape is what the solver needs; the judge only ranks its minima.
    """
    from warp_sdf.planning.solver import Evaluation, SolverConfig, Structure, solve

    cfg = config or HangPlanConfig()
    if model.representation == "pointcloud":
        raise UsageError("a point-cloud hang model takes no pose gradient through an SDF: plan with the SDF model, "
                         "or use sampling (--method sampling)")
    model.check_grid(scene)
    t0 = time.perf_counter()
    ev0 = model.evaluations
    rng = np.random.default_rng(np.random.SeedSequence(int(cfg.seed), spawn_key=(0x4A6,)))

    starts, prefer_handle = cfg.starts, cfg.prefer_handle
    if starts == "auto":
        starts = "mixed" if handle_starts_possible(scene) else "uniform"
        prefer_handle = prefer_handle or starts == "mixed"

    # the start pools, drawn in this order; "mixed" splits the presample and the restarts between them
    samplers = {"handle": lambda k: handle_poses(rng, k, scene),
                "uniform": lambda k: random_poses(rng, k, scene.region, scene.grid)}
    pools = ["handle", "uniform"] if starts == "mixed" else [starts]

    def shares(total: int) -> list[int]:
        parts = [int(total) // len(pools)] * len(pools)
        parts[-1] += int(total) - sum(parts)
        return parts

    def top_scored(cand: np.ndarray, k: int) -> np.ndarray:
        hc, cc = evaluate_poses(scene, model, torch.as_tensor(cand), cfg.sharpness)
        score = np.maximum(hc - cfg.margin * model.h_threshold, 0) / model.h_threshold + \
            np.maximum(cc / cfg.coll_tol - cfg.coll_margin, 0)
        return cand[np.argsort(score + 1e-3 * hc, kind="stable")[:k]]

    if initial_poses is not None:
        q_init = np.asarray(initial_poses, np.float64).reshape(-1, 7)
    elif cfg.presample > cfg.restarts:
        q_init = np.concatenate([top_scored(samplers[p](n), k)
                                 for p, n, k in zip(pools, shares(cfg.presample), shares(cfg.restarts))])
    else:
        q_init = np.concatenate([samplers[p](k) for p, k in zip(pools, shares(cfg.restarts))])
    q0 = torch.as_tensor(q_init[:, 3:] / np.linalg.norm(q_init[:, 3:], axis=1, keepdims=True))
    lo = torch.as_tensor(scene.region[0])
    hi = torch.as_tensor(scene.region[1])
    h_thr = model.h_threshold
    target = cfg.margin * h_thr
    tol = cfg.coll_tol

    def fn(x: torch.Tensor, index: torch.Tensor) -> Evaluation:
        # the solver's variables stay on the CPU in float64; rendering and the networks run on the model's device
        q = pose_from_x(x, q0[index].to(x.dtype))
        qd = q.to(model.device)
        mug = _render(scene, qd.float())
        h = model.energy(scene, qd, mug).to(x.device)
        c = _coll(scene, mug, cfg.sharpness).to(x.device, x.dtype)
        g_h = ((h - target) / h_thr)[:, None]
        g_c = (c / tol - cfg.coll_margin)[:, None]
        r = x[:, :3]
        g_b = torch.cat([(lo.to(x.dtype) - r), (r - hi.to(x.dtype))], dim=1) / cfg.pos_scale
        empty = x.new_zeros(x.shape[0], 0)
        return Evaluation(cost=empty, eq=empty, ineq=torch.cat([g_h, g_c, g_b], dim=1),
                          blocks=[g_h, g_c, g_b])

    x0 = torch.cat([torch.as_tensor(q_init[:, :3]), torch.zeros(len(q_init), 3, dtype=torch.float64)], dim=1)
    scale = torch.tensor([cfg.pos_scale] * 3 + [cfg.rot_scale] * 3, dtype=torch.float64)
    # groups: H_hang (one backward pass through the CNN), H_coll, the six bounds (cheap, one each)
    m = 8
    structure = Structure(group=torch.arange(m), support=torch.ones(m, 6, dtype=torch.bool))

    scfg = SolverConfig(outer_iterations=cfg.outer_iterations, inner_iterations=cfg.inner_iterations,
                        violation_tol=1e-9, stop_when_feasible=True, max_step=cfg.max_step,
                        enough_feasible=int(cfg.enough_found), mu0=10.0)
    res = solve(fn, x0, scfg, x_scale=scale, structure=structure, progress=progress)
    history = [{k: (float(v) if isinstance(v, (int, float)) else v) for k, v in row.items()
                if isinstance(v, (int, float, str))} for row in res.history]
    with torch.no_grad():
        q_final = pose_from_x(res.x, q0.to(res.x.dtype)).double()
        q_final[:, 3:] = q_final[:, 3:] / q_final[:, 3:].norm(dim=1, keepdim=True)
    poses = q_final.numpy()
    h, c = evaluate_poses(scene, model, q_final, cfg.sharpness)
    prefer = None
    if prefer_handle and handle_starts_possible(scene):
        from warp_sdf.sim.scenes import handle_threaded

        prefer = np.asarray(handle_threaded(scene.mug, scene.hook, poses), bool)
    best, found = _choose(h, c, _in_region(scene, poses), h_thr, tol, prefer)
    timing = {k: float(v) for k, v in (res.timing or {}).items()}
    judge_h = None
    if judge is not None and found.any():
        judge.check_grid(scene)
        t_j = time.perf_counter()
        idx = np.flatnonzero(found)
        judge_h, _ = evaluate_poses(scene, judge, q_final[torch.as_tensor(idx)], cfg.sharpness)
        best = int(idx[np.lexsort((h[idx], judge_h))[0]])  # least judge H, then least model H
        timing["judge_s"] = time.perf_counter() - t_j
    return HangPlan(pose=poses[best], found=bool(found[best]), h_hang=float(h[best]), h_coll=float(c[best]),
                    h_threshold=h_thr, coll_tol=tol, restart=best, poses=poses, initial_poses=q_init,
                    restart_h_hang=h, restart_h_coll=c, restart_found=found,
                    evaluations=model.evaluations - ev0, seconds=time.perf_counter() - t0,
                    method="optimisation", history=history, timing=timing,
                    judge_h_hang=None if judge_h is None else np.asarray(judge_h))


def sample_hang(scene: HangScene, model: HangModel, *, budget: int, kappa: float | None = None,
                coll_tol: float = COLL_TOL, batch: int = 20, seed: int = 0, sharpness=None) -> HangPlan:
    """Sampling only: uniform poses in X, in batches, until one has H_hang <= kappa and H_coll <= coll_tol.

    Args:
        budget: model evaluations (samples) at most.
        kappa: the acceptance threshold on H_hang (default: the model's h_threshold).
    Returns:
        the first accepted sample, else the one closest to acceptance (verdict "infeasible").
    """
    model.check_grid(scene)
    t0 = time.perf_counter()
    ev0 = model.evaluations
    kappa = model.h_threshold if kappa is None else float(kappa)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x5A3,)))
    all_q, all_h, all_c = [], [], []
    used = 0
    while used < budget:
        n = min(batch, budget - used)
        q = random_poses(rng, n, scene.region, scene.grid)
        h, c = evaluate_poses(scene, model, torch.as_tensor(q), sharpness, batch=batch)
        all_q.append(q), all_h.append(h), all_c.append(c)
        used += n
        if np.any((h <= kappa) & (c <= coll_tol)):
            break
    q, h, c = np.concatenate(all_q), np.concatenate(all_h), np.concatenate(all_c)
    ok = (h <= kappa) & (c <= coll_tol)
    if ok.any():
        best = int(np.flatnonzero(ok)[0])
    else:
        best = int(np.argmin(np.maximum(h / kappa - 1, 0) + np.maximum(c / coll_tol - 1, 0)))
    return HangPlan(pose=q[best], found=bool(ok[best]), h_hang=float(h[best]), h_coll=float(c[best]),
                    h_threshold=kappa, coll_tol=coll_tol, restart=best, poses=q[best:best + 1],
                    initial_poses=q[best:best + 1], restart_h_hang=h[best:best + 1], restart_h_coll=c[best:best + 1],
                    restart_found=ok[best:best + 1], evaluations=model.evaluations - ev0,
                    seconds=time.perf_counter() - t0, method="sampling",
                    history=[{"samples": int(len(q)), "accepted": int(ok.sum())}])
