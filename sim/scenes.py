"""Newton scenes on Warp's CPU device: planar pushing and mug-on-hook drop tests.

Both tasks replicate independent scenes as separate worlds of ONE Newton model, so
that one XPBD step advances all of them (on the CPU, Newton's cost is mostly per
kernel launch, so hundreds of worlds cost little more than one). The single-scene
functions (:func:`push_episode`, :func:`hang_test`) are the batched ones with one
world.

Collision models: Newton's SDF and hydroelastic contacts need CUDA, so objects
collide through convex primitives only (boxes, spheres, capsules, cylinders, convex
hulls). :mod:`warp_sdf.sim.shapes` objects bring their own primitives; a plain
:class:`trimesh.Trimesh` is used as its convex hull when it is convex and otherwise
decomposed into boxes on a voxel grid (voxels whose centre is inside, merged
greedily), which keeps a mug handle's hole open where a single hull would fill it.

Physics (chosen in :class:`PushSceneConfig`, :class:`HangSceneConfig`; see
``docs/benchmarks.md``, section "Simulation", for the cost of each choice):
XPBD (:class:`newton.solvers.SolverXPBD`), Coulomb friction (Newton averages the two
shapes' coefficients; every shape of a scene gets the scene's ``friction``, so the
pair coefficient is exactly that value), no restitution, gravity -9.81 m/s^2 along z.
The pusher is a kinematic sphere: its pose is prescribed at every substep by
linear interpolation between the waypoints, its velocity set to match (XPBD uses it
for friction), and its contacts with the table are filtered out.

Everything runs on the CPU and is deterministic: the same inputs give the same
outputs bit for bit (Warp's CPU launches run serially).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple, Sequence

import numpy as np

from warp_sdf.errors import UsageError
from warp_sdf.sim.geometry import positive

__all__ = [
    "PushSceneConfig",
    "HangSceneConfig",
    "PushBatch",
    "HangResult",
    "push_episode",
    "push_episodes",
    "hang_test",
    "hang_tests",
    "collision_model",
    "handle_threaded",
    "lowest_z",
    "planar_pose",
]

_DEVICE = "cpu"
_PARK_HEIGHT = 5000.0  # [m] above its world: where a drop-test mug whose outcome is decided waits (falling)


# ============================================================================ configs


@dataclass(frozen=True)
class PushSceneConfig:
    """Physics of the pushing scenes.

    Attributes:
        dt: control step [s]; one pusher waypoint per step.
        substeps: simulation substeps per control step (sim dt = dt / substeps).
        iterations: XPBD constraint iterations per substep.
        friction: Coulomb coefficient of table-object and pusher-object contacts.
        density: object density [kg/m^3].
        contact_tol: the pusher "touches" the object when their surfaces are closer
            than this at any substep of a control step [m].
        rigid_gap: contact detection distance beyond touching [m] (speculative
            contacts; larger is safer for fast motion, smaller is cheaper).
        voxel_pitch: voxel size for decomposing a non-convex trimesh input [m].
        upright: lock the object's roll and pitch with a D6 joint to the world (x, y, z
            and yaw stay free, the table carries the weight and gives the friction).
            The pusher acts below the centre of mass, so tipping is not part of the
            task. Off by default: in XPBD the lock can blow up for small, light
            boxes (angular velocity ~1e6 rad/s seen for a 4.6 x 7.1 cm box); free
            bodies tilt less than 1 degree in the benchmark pushes.
        sleep_speed: an object that the pusher does not touch in a substep and moves
            slower than this [m/s] (and turns slower than ``sleep_speed / 0.1 m``) is
            put to sleep for that substep: its pose is kept, its velocity zeroed. XPBD
            otherwise lets objects whose table contacts are not symmetric about the
            centre of mass creep (L-shapes: about 1-2 mm/s at 10-20 substeps). An object
            this slow would stop within sleep_speed^2 / (2 friction g) (2.5 um at the
            defaults) anyway. 0 disables sleeping (Bullet, used by the paper, sleeps too).
        start_overlap_tol: a batch whose pusher starts inside its object deeper than
            this raises :class:`warp_sdf.errors.UsageError` (a ValueError; a kinematic
            pusher inside a body would eject it violently) [m].
    """

    dt: float = 0.1
    substeps: int = 20
    iterations: int = 4
    friction: float = 0.5
    density: float = 500.0
    contact_tol: float = 1e-3
    rigid_gap: float = 0.01
    voxel_pitch: float = 0.005
    upright: bool = False
    sleep_speed: float = 0.005
    start_overlap_tol: float = 1e-3

    def __post_init__(self):
        if self.start_overlap_tol < 0:
            raise ValueError(f"start_overlap_tol must be >= 0 [m], got {self.start_overlap_tol}")
        if self.sleep_speed < 0:
            raise ValueError(f"sleep_speed must be >= 0 [m/s], got {self.sleep_speed}")
        positive("dt", self.dt)
        positive("density", self.density)
        positive("rigid_gap", self.rigid_gap)
        positive("voxel_pitch", self.voxel_pitch)
        if self.contact_tol < 0:
            raise ValueError(f"contact_tol must be >= 0 [m], got {self.contact_tol}")
        if self.friction < 0:
            raise ValueError(f"friction must be >= 0, got {self.friction}")
        for name in ("substeps", "iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

    @property
    def sim_dt(self) -> float:
        """Simulation substep [s]."""
        return self.dt / self.substeps


@dataclass(frozen=True)
class HangSceneConfig:
    """Physics and success criterion of the mug drop tests.

    A mug is simulated from its release until its outcome is decided: it reached
    the ground (not held); or it came to rest: its mean pose over the last
    ``rest_time`` lies within ``rest_speed * rest_time`` (and turned less than
    ``rest_angular_speed * rest_time``) of its mean pose over the ``rest_time``
    before, i.e. its mean speeds over two windows are below the thresholds
    (poses sampled every ``check_interval``); or the time limit ``settle_time``
    passed. Mean poses, not the instantaneous speed: a mug hanging by its handle
    swings about the bar for many seconds (XPBD has no damping), and swinging in
    place is at rest in this sense, while a mug that slides off drifts. A mug at
    rest above the ground next to the hook is held, and so is one still on the
    hook at the time limit: in XPBD some mugs creep along the bar at 1-2 mm/s
    for tens of seconds (static friction is not enforced exactly), towards the
    post, where they stay; the ones that slide off do so within the limit. With ``rest_speed = 0``
    there is no rest test: every mug is simulated for ``settle_time`` and judged
    by its state at the end (held when slower than ``max_final_speed``), the rule
    of datasets made before this option (with ``settle_time`` 1 s).

    Attributes:
        settle_time: time limit after release [s].
        rest_speed: drift speed of the mug's mean position below which it is at rest [m/s].
        rest_angular_speed: drift speed of its mean orientation below which it is at rest [rad/s].
        rest_time: the length of each of the two windows compared [s].
        check_interval: time between rest and ground checks [s].
        screen_time: drop tests whose outcome is still open at this time are simulated
            again from their start, in a batch of their own, up to ``settle_time``
            (the few mugs on the hook then cost far less than the whole batch run
            that long); a world's simulation does not depend on the other worlds of
            its batch, so the outcome is the same. 0 (or >= ``settle_time``) runs
            one batch to the end.
        sim_dt: simulation substep [s].
        iterations: XPBD constraint iterations per substep.
        friction: Coulomb coefficient of all contacts.
        density: mug density [kg/m^3] (ceramic-like mass does not change kinematics).
        ground_clearance: held only when the mug's lowest point is above this height [m].
        collision_tol: the start pose is in collision when any mug primitive
            penetrates the hook or the ground deeper than this [m].
        rigid_gap: contact detection distance beyond touching [m].
        voxel_pitch: voxel size for decomposing a non-convex trimesh input [m].
        max_final_speed: without a rest test, a mug faster than this at the end is
            not held (a solver blow-up is not held) [m/s].
        skip_decided: stop simulating a mug once its outcome is decided (parked far
            above its world, where it touches nothing): a start in collision (fails by
            definition; final pose and lowest z NaN), a mug that reached the ground
            (final pose where it landed) or one at rest (final pose where it rested).
    """

    settle_time: float = 10.0
    rest_speed: float = 0.001
    rest_angular_speed: float = 0.02
    rest_time: float = 1.0
    check_interval: float = 0.05
    screen_time: float = 1.0
    sim_dt: float = 1.0 / 300.0
    max_final_speed: float = 2.0
    skip_decided: bool = True
    iterations: int = 4
    friction: float = 0.5
    density: float = 1000.0
    ground_clearance: float = 0.005
    collision_tol: float = 5e-4
    rigid_gap: float = 0.01
    voxel_pitch: float = 0.002

    def __post_init__(self):
        for name in ("settle_time", "sim_dt", "density", "rigid_gap", "voxel_pitch", "check_interval"):
            positive(name, getattr(self, name))
        if int(self.iterations) < 1:
            raise ValueError(f"iterations must be a positive integer, got {self.iterations}")
        if self.friction < 0:
            raise ValueError(f"friction must be >= 0, got {self.friction}")
        if self.collision_tol < 0 or self.ground_clearance < 0:
            raise ValueError("collision_tol and ground_clearance must be >= 0 [m]")
        if min(self.rest_speed, self.rest_angular_speed, self.rest_time, self.screen_time) < 0:
            raise ValueError(f"rest_speed, rest_angular_speed, rest_time and screen_time must be >= 0, got "
                             f"{self.rest_speed}, {self.rest_angular_speed}, {self.rest_time}, {self.screen_time}")
        if self.rest_speed > 0 and (self.rest_angular_speed <= 0 or self.rest_time < self.check_interval):
            raise ValueError("a rest test needs rest_angular_speed > 0 and rest_time >= check_interval")
        if 0.5 * 9.81 * self.settle_time ** 2 > 0.9 * _PARK_HEIGHT:
            raise ValueError(f"settle_time={self.settle_time} s is too long: a parked mug would fall back into "
                             f"its world (parked {_PARK_HEIGHT} m above it)")

    @property
    def step_count(self) -> int:
        """Substeps simulated at most per drop test."""
        return int(math.ceil(self.settle_time / self.sim_dt - 1e-9))

    @property
    def check_every(self) -> int:
        """Substeps between rest and ground checks."""
        return max(1, int(round(self.check_interval / self.sim_dt)))

    @property
    def rest_test(self) -> bool:
        """Whether mugs are judged at rest (else by their state after ``settle_time``)."""
        return self.rest_speed > 0

    @property
    def rest_checks(self) -> int:
        """Pose samples per rest window."""
        return max(1, int(round(self.rest_time / (self.check_every * self.sim_dt))))


# ============================================================================ small math


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions in (x, y, z, w) order."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) quaternions (x, y, z, w)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def planar_pose(body_q: np.ndarray) -> np.ndarray:
    """Planar pose (..., 3) [x, y, yaw] of (..., 7) SE(3) poses [x, y, z, qx, qy, qz, qw]."""
    q = np.asarray(body_q, dtype=np.float64)
    x, y, z, w = q[..., 3], q[..., 4], q[..., 5], q[..., 6]
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([q[..., 0], q[..., 1], yaw], axis=-1)


# ============================================================================ collision models


def _greedy_boxes(occ: np.ndarray) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """Cover the True voxels of ``occ`` (X, Y, Z) exactly with disjoint boxes [lo, hi)."""
    occ = occ.copy()
    boxes = []
    X, Y, Z = occ.shape
    for i, j, k in zip(*np.nonzero(occ)):
        if not occ[i, j, k]:
            continue
        k1 = k + 1
        while k1 < Z and occ[i, j, k1]:
            k1 += 1
        j1 = j + 1
        while j1 < Y and occ[i, j1, k:k1].all():
            j1 += 1
        i1 = i + 1
        while i1 < X and occ[i1, j:j1, k:k1].all():
            i1 += 1
        occ[i:i1, j:j1, k:k1] = False
        boxes.append(((i, j, k), (i1, j1, k1)))
    return boxes


# (mesh content hash, voxel pitch) -> primitives: decomposing a mesh is costly, and
# datagen / plan checking drop the same mug many times
_COLLISION_CACHE: dict = {}


def collision_model(shape, voxel_pitch: float = 0.002):
    """Collision primitives of a shape in its own frame.

    Args:
        shape: a shapes object with ``primitives`` (PushShape, MugShape, HookShape), or a
            :class:`trimesh.Trimesh` (its convex hull when convex, otherwise voxel boxes).
        voxel_pitch: voxel size for non-convex meshes [m].

    Returns:
        A tuple of :class:`warp_sdf.sim.shapes.Primitive` in the shape's frame.
    """
    import trimesh

    from warp_sdf.sim.shapes import Primitive

    if hasattr(shape, "primitives"):
        return tuple(shape.primitives)
    if not isinstance(shape, trimesh.Trimesh):
        raise TypeError(f"shape must be a trimesh.Trimesh or a warp_sdf.sim.shapes object, got {type(shape).__name__}")
    if len(shape.faces) == 0:
        raise ValueError("shape mesh has no faces")
    key = (shape.identifier_hash, float(voxel_pitch))
    if key in _COLLISION_CACHE:
        return _COLLISION_CACHE[key]
    hull = shape.convex_hull
    if shape.is_watertight and (shape.is_convex or abs(hull.volume - abs(shape.volume)) <= 1e-3 * hull.volume):
        prims = (Primitive("convex", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), (), np.asarray(hull.vertices)),)
        _COLLISION_CACHE[key] = prims
        return prims
    pitch = float(voxel_pitch)
    lo, hi = shape.bounds
    n = np.maximum(np.ceil((hi - lo) / pitch).astype(int), 1)
    origin = 0.5 * (lo + hi) - 0.5 * n * pitch
    centres = origin + pitch * (np.stack(np.meshgrid(*[np.arange(m) for m in n], indexing="ij"), -1) + 0.5)
    # Inside test by the kernel core's winding-number sign: one Warp launch, robust for
    # meshes that are not watertight (trimesh's ray-based contains() takes minutes here
    # and is undefined on open meshes).
    from warp_sdf.sdf import mesh_sdf_at_points

    inside = (mesh_sdf_at_points(shape, centres.reshape(-1, 3)) < 0.0).reshape(tuple(n))
    if not inside.any():
        raise ValueError(f"voxel_pitch={pitch} m is too coarse for this mesh (no voxel centre inside)")
    prims = []
    for (i0, j0, k0), (i1, j1, k1) in _greedy_boxes(inside):
        a = origin + pitch * np.array([i0, j0, k0])
        b = origin + pitch * np.array([i1, j1, k1])
        c = 0.5 * (a + b)
        prims.append(Primitive("box", (float(c[0]), float(c[1]), float(c[2]), 0.0, 0.0, 0.0, 1.0),
                               tuple(float(v) for v in 0.5 * (b - a))))
    prims = tuple(prims)
    if len(_COLLISION_CACHE) > 64:
        _COLLISION_CACHE.clear()
    _COLLISION_CACHE[key] = prims
    return prims


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) unit quaternions (x, y, z, w)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


# id(prims) -> (prims, per-kind arrays) for lowest_z, which the drop tests call every
# few substeps on the same collision models
_LOWEST_CACHE: dict = {}


def _lowest_table(prims):
    key = id(prims)
    hit = _LOWEST_CACHE.get(key)
    if hit is not None and hit[0] is prims:
        return hit[1]
    cache = isinstance(prims, tuple)  # a list could change after caching
    table = {}
    for kind in ("box", "sphere", "capsule", "cylinder"):
        ps = [p for p in prims if p.kind == kind]
        if ps:
            pose = np.array([p.pose for p in ps], dtype=np.float64)
            params = np.array([tuple(p.params) + (0.0,) * (3 - len(p.params)) for p in ps], dtype=np.float64)
            table[kind] = (pose[:, :3], _quat_matrix(pose[:, 3:] / np.linalg.norm(pose[:, 3:], axis=1, keepdims=True)),
                           params)
    table["convex"] = [(np.asarray(p.pose[:3], dtype=np.float64),
                        _quat_matrix(np.asarray(p.pose[3:], dtype=np.float64) / np.linalg.norm(p.pose[3:])),
                        np.asarray(p.vertices, dtype=np.float64)) for p in prims if p.kind == "convex"]
    if cache:
        if len(_LOWEST_CACHE) > 256:
            _LOWEST_CACHE.clear()
        _LOWEST_CACHE[key] = (prims, table)  # holding prims keeps its id unique
    return table


def lowest_z(prims, poses) -> np.ndarray:
    """Height of the lowest point of a collision model placed at each of ``poses``.

    Args:
        prims: primitives in the body frame.
        poses: (N, 7) body poses [x, y, z, qx, qy, qz, qw].

    Returns:
        (N,) lowest z over all primitives [m] (exact for the primitives); NaN where a
        pose is NaN or has a zero quaternion.
    """
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        q = poses[:, 3:] / np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    r2 = _quat_matrix(q)[:, 2, :]  # (N, 3): world z of a body-frame vector is r2 . v
    best = np.full(len(poses), np.inf)
    table = _lowest_table(prims)
    for kind in ("box", "sphere", "capsule", "cylinder"):
        if kind not in table:
            continue
        pos, rot, par = table[kind]
        cz = poses[:, 2:3] + r2 @ pos.T  # (N, P) primitive centres' heights
        # (N, P, 3): the world z-axis in each primitive's frame (row 2 of R_body R_prim)
        ax = np.einsum("ni,pij->npj", r2, rot)
        if kind == "box":
            z = cz - (np.abs(ax) * par[None]).sum(-1)
        elif kind == "sphere":
            z = cz - par[None, :, 0]
        elif kind == "capsule":
            z = cz - np.abs(ax[..., 2]) * par[None, :, 1] - par[None, :, 0]
        else:  # cylinder along local z
            az = np.clip(np.abs(ax[..., 2]), 0.0, 1.0)
            z = cz - az * par[None, :, 1] - np.sqrt(1.0 - az**2) * par[None, :, 0]
        best = np.minimum(best, z.min(axis=1))
    for pos, rot, verts in table["convex"]:
        cz = poses[:, 2] + r2 @ pos
        best = np.minimum(best, cz + (r2 @ rot @ verts.T).min(axis=1))
    return best


def _add_primitives(builder, body: int, prims, cfg, offset=None) -> list[int]:
    """Add collision primitives to ``body`` (-1: static) of ``builder``; returns shape ids."""
    import newton
    import warp as wp

    ids = []
    for p in prims:
        pose = np.asarray(p.pose, dtype=np.float64)
        if offset is not None:  # static shapes: compose with a world pose
            pos = offset[:3] + _quat_rotate(offset[3:], pose[:3])
            quat = _quat_mul(offset[3:], pose[3:])
            pose = np.concatenate([pos, quat])
        xf = wp.transform(wp.vec3(*pose[:3]), wp.quat(*pose[3:]))
        if p.kind == "box":
            ids.append(builder.add_shape_box(body, xform=xf, hx=p.params[0], hy=p.params[1], hz=p.params[2], cfg=cfg))
        elif p.kind == "sphere":
            ids.append(builder.add_shape_sphere(body, xform=xf, radius=p.params[0], cfg=cfg))
        elif p.kind == "capsule":
            ids.append(builder.add_shape_capsule(body, xform=xf, radius=p.params[0], half_height=p.params[1], cfg=cfg))
        elif p.kind == "cylinder":
            ids.append(builder.add_shape_cylinder(body, xform=xf, radius=p.params[0], half_height=p.params[1], cfg=cfg))
        else:
            mesh = _convex_newton_mesh(p.vertices)
            ids.append(builder.add_shape_convex_hull(body, xform=xf, mesh=mesh, cfg=cfg))
    return ids


_HULL_CACHE: dict = {}


def _convex_newton_mesh(vertices):
    import newton
    import trimesh

    key = (id(vertices), np.asarray(vertices).tobytes()[:64])
    hit = _HULL_CACHE.get(key)
    if hit is not None and hit[0] is vertices:
        return hit[1]
    hull = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64)).convex_hull
    mesh = newton.Mesh(np.asarray(hull.vertices, dtype=np.float32), np.asarray(hull.faces, dtype=np.int32).ravel())
    if len(_HULL_CACHE) > 4096:
        _HULL_CACHE.clear()
    _HULL_CACHE[key] = (vertices, mesh)
    return mesh


def _shape_cfg(builder, friction: float, density: float, gap: float):
    cfg = builder.default_shape_cfg.copy()
    cfg.mu = float(friction)
    cfg.density = float(density)
    cfg.gap = float(gap)
    cfg.restitution = 0.0
    return cfg


def _contact_separation(model, state, contacts):
    """Per-contact (shape0, shape1, signed separation [m]) of the current contact set."""
    n = int(contacts.rigid_contact_count.numpy()[0])
    if n == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0)
    s0 = contacts.rigid_contact_shape0.numpy()[:n]
    s1 = contacts.rigid_contact_shape1.numpy()[:n]
    p0 = contacts.rigid_contact_point0.numpy()[:n].astype(np.float64)
    p1 = contacts.rigid_contact_point1.numpy()[:n].astype(np.float64)
    nrm = contacts.rigid_contact_normal.numpy()[:n].astype(np.float64)
    m0 = contacts.rigid_contact_margin0.numpy()[:n].astype(np.float64)
    m1 = contacts.rigid_contact_margin1.numpy()[:n].astype(np.float64)
    shape_body = model.shape_body.numpy()
    body_q = state.body_q.numpy().astype(np.float64)

    def to_world(shape, p):
        b = shape_body[shape]
        out = p.copy()
        dyn = b >= 0
        if dyn.any():
            q = body_q[b[dyn]]
            out[dyn] = q[:, :3] + _quat_rotate(q[:, 3:], p[dyn])
        return out

    w0 = to_world(s0, p0)
    w1 = to_world(s1, p1)
    d = np.einsum("ij,ij->i", nrm, w1 - w0) - (m0 + m1)
    return s0, s1, d


# ============================================================================ pushing


def _as_shape_list(shapes, count: int | None, name: str = "shapes") -> list:
    if isinstance(shapes, (list, tuple)):
        out = list(shapes)
    else:
        out = [shapes] * (1 if count is None else count)
    if count is not None and len(out) != count:
        raise ValueError(f"{name} must have {count} entries, got {len(out)}")
    if not out:
        raise ValueError(f"{name} must not be empty")
    return out


class PushBatch:
    """N independent pushing scenes as separate worlds of one Newton model, stepped together.

    Each world holds a table (the shared ground plane z = 0), one free object set down
    so that its lowest point touches the table, and a kinematic spherical pusher
    whose centre sits at height ``radius`` (touching the table).

    Args:
        shapes: N shapes (PushShape or trimesh.Trimesh in its own frame, z up), or one
            shape used for every world.
        pusher_radii: (N,) or scalar pusher radius [m].
        object_poses0: (N, 3) planar start poses [x, y, theta] of each object's own
            origin [m, rad].
        pusher_xy0: (N, 2) pusher start centres [m].
        config: :class:`PushSceneConfig`.
        obstacles: per world, a list of static boxes on the table, each ``(center_xy, half_xy,
            yaw, height)`` [m, rad] (anything with those attributes, e.g.
            :class:`warp_sdf.planning.scenes.Obstacle`); None: none. The object collides with
            them; the kinematic pusher goes through them (its path is the plan's).

    Use :meth:`step` with the next waypoint of every pusher; it returns the object
    poses at the end of that control step and whether pusher and object touched.
    """

    def __init__(self, shapes, pusher_radii, object_poses0, pusher_xy0, config: PushSceneConfig | None = None,
                 obstacles=None):
        import newton
        import warp as wp

        self.config = cfg = config or PushSceneConfig()
        if not isinstance(cfg, PushSceneConfig):
            raise TypeError(f"config must be a PushSceneConfig, got {type(cfg).__name__}")
        poses0 = np.asarray(object_poses0, dtype=np.float64)
        if poses0.ndim != 2 or poses0.shape[1] != 3:
            raise ValueError(f"object_poses0 must have shape (N, 3), got {poses0.shape}")
        n = poses0.shape[0]
        pxy0 = np.asarray(pusher_xy0, dtype=np.float64)
        if pxy0.shape != (n, 2):
            raise ValueError(f"pusher_xy0 must have shape ({n}, 2), got {pxy0.shape}")
        radii = np.broadcast_to(np.asarray(pusher_radii, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(radii) & (radii > 0)):
            raise ValueError(f"pusher_radii must be positive [m], got {radii}")
        if not (np.all(np.isfinite(poses0)) and np.all(np.isfinite(pxy0))):
            raise ValueError("object_poses0 and pusher_xy0 must be finite")
        shape_list = _as_shape_list(shapes, n)
        self.world_count = n
        self.radii = radii
        boxes = [_obstacle_boxes(o) for o in (obstacles if obstacles is not None else [()] * n)]
        if len(boxes) != n:
            raise ValueError(f"obstacles must have one list per world ({n}), got {len(boxes)}")

        with wp.ScopedDevice(_DEVICE):
            # Worlds with the same shape and pusher radius share one template builder,
            # replicated in one batched merge; the poses live in the state, not the model.
            groups: dict = {}
            for i, shp in enumerate(shape_list):
                groups.setdefault((id(shp), float(radii[i]), boxes[i]), []).append(i)
            builder = newton.ModelBuilder()
            builder.rigid_gap = cfg.rigid_gap
            scfg = _shape_cfg(builder, cfg.friction, cfg.density, cfg.rigid_gap)
            order = []
            self._z0 = np.zeros(n)
            for (_, radius, world_boxes), idxs in groups.items():
                prims = collision_model(shape_list[idxs[0]], cfg.voxel_pitch)
                self._z0[idxs] = -float(lowest_z(prims, [0, 0, 0, 0, 0, 0, 1.0])[0])
                sub = newton.ModelBuilder()
                sub.rigid_gap = cfg.rigid_gap
                if cfg.upright:
                    b = sub.add_link(label="object")
                    axis = newton.ModelBuilder.JointDofConfig.create_unlimited
                    j = sub.add_joint_d6(-1, b, linear_axes=[axis(newton.Axis.X), axis(newton.Axis.Y), axis(newton.Axis.Z)],
                                         angular_axes=[axis(newton.Axis.Z)])
                    sub.add_articulation([j])
                else:
                    b = sub.add_body(label="object")
                _add_primitives(sub, b, prims, scfg)
                p = sub.add_body(is_kinematic=True, label="pusher")
                sub.add_shape_sphere(p, radius=radius, cfg=scfg)
                for cx, cy, hx, hy, yaw, height in world_boxes:  # static, on the table
                    xf = wp.transform(wp.vec3(cx, cy, 0.5 * height), wp.quat(0.0, 0.0, math.sin(0.5 * yaw),
                                                                             math.cos(0.5 * yaw)))
                    sub.add_shape_box(-1, xform=xf, hx=hx, hy=hy, hz=0.5 * height, cfg=scfg, label="obstacle")
                builder.replicate(sub, len(idxs))
                order.extend(idxs)
            builder.add_ground_plane(cfg=scfg)
            self.model = model = builder.finalize(device=_DEVICE)
            self.solver = newton.solvers.SolverXPBD(model, iterations=int(cfg.iterations))
            self.state0, self.state1 = model.state(), model.state()
            self.control = model.control()
            # The kinematic pusher slides on the table: drop static-kinematic pairs.
            self.collider = _Collider(model, None, include_static_kinematic_pairs=False)
            self.contacts = self.collider.contacts
        # model world w holds input scene order[w]; bodies 2w (object) and 2w + 1 (pusher)
        slot = np.empty(n, dtype=np.int64)
        slot[np.asarray(order)] = np.arange(n)
        self._obj_body = 2 * slot
        self._pusher_body = 2 * slot + 1
        shape_body = model.shape_body.numpy()
        body_scene = np.empty(2 * n, dtype=np.int64)
        body_scene[self._obj_body] = np.arange(n)
        body_scene[self._pusher_body] = np.arange(n)
        is_pusher = np.zeros(2 * n, dtype=bool)
        is_pusher[self._pusher_body] = True
        dyn = shape_body >= 0
        self._shape_pusher_world = np.full(model.shape_count, -1, dtype=np.int64)
        self._shape_object_world = np.full(model.shape_count, -1, dtype=np.int64)
        sb = shape_body[dyn]
        self._shape_pusher_world[dyn] = np.where(is_pusher[sb], body_scene[sb], -1)
        self._shape_object_world[dyn] = np.where(~is_pusher[sb], body_scene[sb], -1)
        q = self.state0.body_q.numpy()
        qd = self.state0.body_qd.numpy()
        th = poses0[:, 2]
        q[self._obj_body] = np.column_stack([poses0[:, 0], poses0[:, 1], self._z0, np.zeros(n), np.zeros(n),
                                             np.sin(0.5 * th), np.cos(0.5 * th)])
        q[self._pusher_body] = np.column_stack([pxy0, radii, np.zeros((n, 3)), np.ones(n)])
        qd[:] = 0.0
        self.state0.body_q.assign(q)
        self.state0.body_qd.assign(qd)
        self._theta_prev = poses0[:, 2].copy()
        self._pusher_xy = pxy0.copy()
        self.time = 0.0
        with wp.ScopedDevice(_DEVICE):
            self.contacts = self.collider.collide(self.state0)
        sep = self._pusher_separation()
        inside = np.flatnonzero(sep < -cfg.start_overlap_tol)
        if len(inside):
            raise UsageError(
                f"the pusher starts inside its object in world(s) {inside[:8].tolist()}"
                f"{' ...' if len(inside) > 8 else ''} (up to {-1e3 * sep[inside].min():.1f} mm deep): "
                "start it outside the object (pusher_xy0)")

    # -- state access ------------------------------------------------------------------
    def object_body_q(self) -> np.ndarray:
        """(N, 7) object poses [x, y, z, qx, qy, qz, qw] of each object's own origin."""
        return self.state0.body_q.numpy()[self._obj_body].astype(np.float64)

    def object_poses(self) -> np.ndarray:
        """(N, 3) planar object poses [x, y, theta]; theta continuous since the start [rad]."""
        p = planar_pose(self.object_body_q())
        # unwrap against the previous step so theta never jumps by 2 pi
        p[:, 2] = self._theta_prev + np.angle(np.exp(1j * (p[:, 2] - self._theta_prev)))
        return p

    @property
    def pusher_xy(self) -> np.ndarray:
        """(N, 2) current pusher centres [m]."""
        return self._pusher_xy.copy()

    def _pusher_separation(self) -> np.ndarray:
        """(N,) smallest signed pusher-object separation in the current contact set [m]
        (inf where they are farther apart than the contact detection gap)."""
        s0, s1, d = _contact_separation(self.model, self.state0, self.contacts)
        sep = np.full(self.world_count, np.inf)
        if len(d):
            pw0, pw1 = self._shape_pusher_world[s0], self._shape_pusher_world[s1]
            ow0, ow1 = self._shape_object_world[s0], self._shape_object_world[s1]
            pair = ((pw0 >= 0) & (ow1 == pw0)) | ((pw1 >= 0) & (ow0 == pw1))
            np.minimum.at(sep, np.where(pw0[pair] >= 0, pw0[pair], pw1[pair]), d[pair])
        return sep

    def _touching(self) -> np.ndarray:
        return self._pusher_separation() <= self.config.contact_tol

    # -- stepping ----------------------------------------------------------------------
    def step(self, pusher_xy) -> tuple[np.ndarray, np.ndarray]:
        """Advance every world by one control step of ``config.dt`` seconds.

        Args:
            pusher_xy: (N, 2) pusher centres at the end of the step [m]; the pusher
                moves on the straight line from its current centre at constant speed.

        Returns:
            (poses, contact): (N, 3) planar object poses at the end of the step
            [m, rad] and (N,) bool, True where pusher and object touched (surfaces
            within ``config.contact_tol``) at any substep.
        """
        import warp as wp

        target = np.asarray(pusher_xy, dtype=np.float64)
        if target.shape != (self.world_count, 2):
            raise ValueError(f"pusher_xy must have shape ({self.world_count}, 2), got {target.shape}")
        if not np.all(np.isfinite(target)):
            raise ValueError("pusher_xy must be finite")
        cfg = self.config
        h = cfg.sim_dt
        start = self._pusher_xy
        vel = (target - start) / cfg.dt
        touch = np.zeros(self.world_count, dtype=bool)
        pb = self._pusher_body
        with wp.ScopedDevice(_DEVICE):
            for k in range(cfg.substeps):
                a = (k + 1) / cfg.substeps
                xy = start + a * (target - start)
                q = self.state0.body_q.numpy()
                qd = self.state0.body_qd.numpy()
                q[pb, 0], q[pb, 1], q[pb, 2] = xy[:, 0], xy[:, 1], self.radii
                q[pb, 3:] = (0.0, 0.0, 0.0, 1.0)
                qd[pb, :] = 0.0
                qd[pb, 0], qd[pb, 1] = vel[:, 0], vel[:, 1]
                self.state0.body_q.assign(q)
                self.state0.body_qd.assign(qd)
                self.state0.clear_forces()
                self.contacts = self.collider.collide(self.state0)
                touching = self._touching()
                touch |= touching
                # XPBD updates state_in in place too: keep the pre-step object poses
                q_before = self.state0.body_q.numpy()[self._obj_body].copy() if cfg.sleep_speed > 0 else None
                self.solver.step(self.state0, self.state1, self.control, self.contacts, h)
                if cfg.sleep_speed > 0:
                    self._sleep(~touching, q_before)
                self.state0, self.state1 = self.state1, self.state0
        self._pusher_xy = target.copy()
        self.time += cfg.dt
        poses = self.object_poses()
        self._theta_prev = poses[:, 2].copy()
        return poses, touch

    def _sleep(self, free: np.ndarray, q_before: np.ndarray) -> None:
        """Keep the pre-step pose ``q_before`` (N, 7) of untouched objects slower than ``sleep_speed``."""
        ob = self._obj_body
        qd1 = self.state1.body_qd.numpy()
        v = np.linalg.norm(qd1[ob, :3], axis=1)
        w = np.linalg.norm(qd1[ob, 3:], axis=1)
        s = self.config.sleep_speed
        asleep = free & (v < s) & (w * 0.1 < s)
        if asleep.any():
            idx = ob[asleep]
            q1 = self.state1.body_q.numpy()
            q1[idx] = q_before[asleep]
            qd1[idx] = 0.0
            self.state1.body_q.assign(q1)
            self.state1.body_qd.assign(qd1)

    def run(self, pusher_xy) -> tuple[np.ndarray, np.ndarray]:
        """Step through (N, T, 2) waypoints; returns (N, T, 3) poses and (N, T) contact flags."""
        path = np.asarray(pusher_xy, dtype=np.float64)
        if path.ndim != 3 or path.shape[0] != self.world_count or path.shape[2] != 2:
            raise ValueError(f"pusher_xy must have shape ({self.world_count}, T, 2), got {path.shape}")
        T = path.shape[1]
        poses = np.zeros((self.world_count, T, 3))
        touch = np.zeros((self.world_count, T), dtype=bool)
        for t in range(T):
            poses[:, t], touch[:, t] = self.step(path[:, t])
        return poses, touch


def _merge_config(config, cls, **overrides):
    if config is None:
        config = cls()
    elif not isinstance(config, cls):
        raise TypeError(f"config must be a {cls.__name__}, got {type(config).__name__}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return replace(config, **overrides) if overrides else config


def _obstacle_boxes(obstacles) -> tuple:
    """A world's obstacles as a hashable tuple of ``(cx, cy, hx, hy, yaw, height)``."""
    out = []
    for o in obstacles or ():
        c = np.asarray(getattr(o, "center"), dtype=np.float64).reshape(2)
        h = np.asarray(getattr(o, "half_extents"), dtype=np.float64).reshape(2)
        yaw, height = float(getattr(o, "yaw", 0.0)), float(getattr(o, "height", 0.05))
        if not (np.all(h > 0) and height > 0 and np.all(np.isfinite(c)) and math.isfinite(yaw)):
            raise ValueError(f"an obstacle needs a finite center, positive half_extents and height, got {o!r}")
        out.append((float(c[0]), float(c[1]), float(h[0]), float(h[1]), yaw, height))
    return tuple(out)


def push_episodes(shapes, pusher_radii, pusher_xy, object_poses0, *, pusher_xy0=None,
                  config: PushSceneConfig | None = None, dt: float | None = None,
                  friction: float | None = None, obstacles=None) -> tuple[np.ndarray, np.ndarray]:
    """Batched :func:`push_episode`: N scenes as separate worlds of one model, advanced together.

    Args:
        shapes: N shapes (PushShape or trimesh.Trimesh), or one shape for all.
        pusher_radii: (N,) or scalar [m].
        pusher_xy: (N, T, 2) pusher centres at the end of each control step [m]. Pad
            shorter episodes by repeating their last waypoint (a resting pusher).
        object_poses0: (N, 3) planar start poses of the objects' own origins [m, rad].
        pusher_xy0: (N, 2) pusher start centres [m]; ``pusher_xy[:, 0]`` when None
            (then the first step holds the pusher still).
        config: :class:`PushSceneConfig`; ``dt`` and ``friction`` override its fields.
        obstacles: per scene, its static boxes (see :class:`PushBatch`); None: none.

    Returns:
        (poses, contact): (N, T, 3) object poses [x, y, theta] at the end of each
        step (theta continuous from the start's theta) and (N, T) bool contact flags.
    """
    cfg = _merge_config(config, PushSceneConfig, dt=dt, friction=friction)
    path = np.asarray(pusher_xy, dtype=np.float64)
    if path.ndim != 3 or path.shape[2] != 2 or path.shape[1] < 1:
        raise ValueError(f"pusher_xy must have shape (N, T, 2) with T >= 1, got {path.shape}")
    p0 = path[:, 0] if pusher_xy0 is None else np.asarray(pusher_xy0, dtype=np.float64)
    batch = PushBatch(shapes, pusher_radii, object_poses0, p0, cfg, obstacles=obstacles)
    return batch.run(path)


def push_episode(shape, pusher_radius: float, pusher_xy, object_pose0=(0.0, 0.0, 0.0), dt: float | None = None,
                 friction: float | None = None, *, pusher_xy0=None, config: PushSceneConfig | None = None,
                 return_contact: bool = False, obstacles=None):
    """Push one object on the table with a kinematic spherical pusher.

    Args:
        shape: trimesh.Trimesh in its own frame (z up) or a PushShape; set down so its
            lowest point touches the table.
        pusher_radius: sphere radius [m]; the centre moves at height ``pusher_radius``.
        pusher_xy: (T, 2) pusher centre at the end of each control step of ``dt`` [m].
        object_pose0: planar start pose (x, y, yaw) of the shape's own origin [m, rad].
        dt: control step [s]; None: ``config.dt`` (0.1 s by default).
        friction: Coulomb coefficient of table-object and pusher-object contacts; None:
            ``config.friction`` (0.5 by default).
        pusher_xy0: (2,) pusher start centre [m]; ``pusher_xy[0]`` when None.
        config: :class:`PushSceneConfig` for the physics (substeps, ...); ``dt`` and
            ``friction``, when given here, override its fields.
        return_contact: also return the (T,) contact flags.
        obstacles: static boxes on the table (see :class:`PushBatch`).

    Returns:
        (T, 3) planar poses [x, y, theta] of the shape's origin at the end of each step
        (and the (T,) bool contact flags when ``return_contact``).
    """
    path = np.asarray(pusher_xy, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 1:
        raise ValueError(f"pusher_xy must have shape (T, 2) with T >= 1, got {path.shape}")
    pose0 = np.asarray(object_pose0, dtype=np.float64)
    if pose0.shape != (3,):
        raise ValueError(f"object_pose0 must be (x, y, theta), got shape {pose0.shape}")
    p0 = None if pusher_xy0 is None else np.asarray(pusher_xy0, dtype=np.float64).reshape(1, 2)
    config = _merge_config(config, PushSceneConfig, dt=dt, friction=friction)
    poses, touch = push_episodes([shape], [float(pusher_radius)], path[None], pose0[None],
                                 pusher_xy0=p0, config=config, obstacles=None if obstacles is None else [obstacles])
    return (poses[0], touch[0]) if return_contact else poses[0]


# ============================================================================ hanging



# Contact slots per world for the drop tests. Newton's automatic estimate (600 per world
# for a mug of 25 primitives next to a hook) sizes XPBD's contact solve, which runs one
# thread per slot whether used or not: at 2,000 worlds that launch took 75 % of a drop
# test. A drop world holds about 12 contacts (deep starts included); a buffer that
# overflows grows (see _Collider), so this is a speed setting, not a limit.
_HANG_CONTACTS_PER_WORLD = 48
_HANG_CONTACTS_MIN = 1024  # a few deep starts in a small batch need no growth (and no Newton warning)


class _Collider:
    """A Newton collision pipeline whose contact buffer grows instead of dropping contacts.

    ``collide(state)`` runs the pipeline; when the buffer ends up full (Newton then
    reports ``rigid_contact_count >= rigid_contact_max``: some paths count the
    contacts they drop, others stop counting at the capacity), the pipeline is rebuilt
    with 4x the slots and the same state is collided again, so a step never runs on a
    truncated contact set.

    Args:
        model: the finalized Newton model.
        capacity: initial contact slots; None for Newton's own estimate.
        **kwargs: further :class:`newton.CollisionPipeline` options.
    """

    def __init__(self, model, capacity: int | None = None, **kwargs):
        self.model, self.kwargs = model, kwargs
        self._build(capacity)

    def _build(self, capacity):
        import newton

        self.pipeline = newton.CollisionPipeline(self.model, rigid_contact_max=capacity, **self.kwargs)
        self.contacts = self.pipeline.contacts()
        self.capacity = int(self.contacts.rigid_contact_max)

    def collide(self, state):
        while True:
            self.pipeline.collide(state, self.contacts)
            # A full buffer may have dropped contacts without counting them (Newton skips
            # a pair once the count reaches the capacity), so full counts as overflow.
            if int(self.contacts.rigid_contact_count.numpy()[0]) < self.capacity:
                return self.contacts
            self._build(4 * self.capacity)


def _simulate_drops(model, cfg, poses, mug_body, is_mug_shape, groups, mug_hulls, capacity: int):
    """Release every mug at its pose and step until each is decided; see :func:`hang_tests`.

    Returns a dict, all indexed by input scene: ``final`` poses, ``speed`` at the
    end, ``start_free``, ``grounded``, ``settled`` (came to rest), ``decided``,
    ``parked`` poses (where each decided mug was parked) and ``time`` [s] of each
    decision (the time limit for an undecided mug).
    """
    import newton

    n = len(poses)
    solver = newton.solvers.SolverXPBD(model, iterations=int(cfg.iterations))
    s0, s1 = model.state(), model.state()
    control = model.control()
    collider = _Collider(model, int(capacity))
    q = s0.body_q.numpy()
    q[mug_body] = poses
    s0.body_q.assign(q)
    qd = s0.body_qd.numpy()
    qd[:] = 0.0
    s0.body_qd.assign(qd)
    # start collision: any contact of a mug primitive with a non-mug shape, deeper than the tolerance
    contacts = collider.collide(s0)
    c0, c1, d = _contact_separation(model, s0, contacts)
    start_free = np.ones(n, dtype=bool)
    if len(d):
        deep = d < -cfg.collision_tol
        w0, w1 = is_mug_shape[c0], is_mug_shape[c1]
        cross = (w0 >= 0) != (w1 >= 0)  # mug vs hook / ground (not mug vs itself)
        bad = deep & cross
        start_free[np.where(w0[bad] >= 0, w0[bad], w1[bad])] = False
    # Mugs whose outcome is decided (a start in collision; a mug that reached the
    # ground, which can no longer end on the hook; a mug at rest) are parked far
    # above their world, where they touch nothing and cost next to nothing, instead
    # of being simulated on.
    grounded = np.zeros(n, dtype=bool)
    settled = np.zeros(n, dtype=bool)
    decided = ~start_free if cfg.skip_decided else np.zeros(n, dtype=bool)
    parked_pose = np.full((n, 7), np.nan)
    time = np.full(n, float(cfg.step_count * cfg.sim_dt))
    time[~start_free] = 0.0
    # the mug poses at the last 2 * rest_checks checks (a ring), for the rest test
    k_win = cfg.rest_checks
    history = np.zeros((2 * k_win, n, 7))
    seen = 0

    def park(which):
        bq = s0.body_q.numpy()
        parked_pose[which] = bq[mug_body[which]]
        if not cfg.skip_decided:
            return
        bq[mug_body[which], 2] += _PARK_HEIGHT
        s0.body_q.assign(bq)
        bqd = s0.body_qd.numpy()
        bqd[mug_body[which]] = 0.0
        s0.body_qd.assign(bqd)

    if decided.any():
        park(decided)
    check_every = cfg.check_every
    h = cfg.sim_dt
    for k in range(cfg.step_count):
        if decided.all():
            break
        contacts = collider.collide(s0)
        s0.clear_forces()
        solver.step(s0, s1, control, contacts, h)
        s0, s1 = s1, s0
        if (k + 1) % check_every:
            continue
        open_ = ~(decided | grounded | settled)
        if not open_.any():
            continue
        t_now = (k + 1) * h
        now = s0.body_q.numpy()[mug_body].astype(np.float64)
        low = np.full(n, np.inf)
        for idxs in groups.values():
            low[idxs] = lowest_z(mug_hulls[idxs[0]], now[idxs])
        new_ground = (low < cfg.ground_clearance) & open_
        new_rest = np.zeros(n, dtype=bool)
        if cfg.rest_test:
            history[seen % (2 * k_win)] = now
            seen += 1
            if seen >= 2 * k_win:  # both windows are after the release
                ring = np.roll(history, -(seen % (2 * k_win)), axis=0)  # oldest first
                drift, turn = _window_drift(ring[:k_win], ring[k_win:])
                span = k_win * check_every * h
                still = (drift < cfg.rest_speed * span) & (turn < cfg.rest_angular_speed * span)
                new_rest = still & open_ & ~new_ground
        new = new_ground | new_rest
        if new.any():
            grounded |= new_ground
            settled |= new_rest
            time[new] = t_now
            if cfg.skip_decided:
                decided |= new
            park(new)
    final = s0.body_q.numpy()[mug_body].astype(np.float64)
    final_speed = np.linalg.norm(s0.body_qd.numpy()[mug_body][:, :3].astype(np.float64), axis=1)
    return {"final": final, "speed": final_speed, "start_free": start_free, "grounded": grounded,
            "settled": settled, "decided": decided, "parked": parked_pose, "time": time}


def _window_drift(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far the mean pose moved from one window of samples to the next.

    Args:
        first, second: (K, N, 7) poses [x, y, z, qx, qy, qz, qw] sampled over two
            consecutive windows.
    Returns:
        (N,) distance between the mean positions [m] and (N,) angle between the
        mean orientations [rad] (quaternions sign-aligned to the last sample and
        averaged: the mean of a swing about a fixed pose is that pose).
    """
    ref = second[-1, :, 3:]

    def mean_quat(q):
        sign = np.where(np.einsum("kni,ni->kn", q, ref) < 0, -1.0, 1.0)
        m = (q * sign[..., None]).mean(axis=0)
        return m / np.linalg.norm(m, axis=-1, keepdims=True)

    drift = np.linalg.norm(second[..., :3].mean(axis=0) - first[..., :3].mean(axis=0), axis=-1)
    dot = np.abs(np.einsum("ni,ni->n", mean_quat(first[..., 3:]), mean_quat(second[..., 3:])))
    return drift, 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


class HangResult(NamedTuple):
    """Outcome of a batch of drop tests.

    Attributes:
        success: (N,) bool, held by the hook at rest (or, without a rest test, at the
            end) AND the start was collision-free: the label (paper sec. 7.1).
        start_collision_free: (N,) bool, no mug primitive penetrated hook or ground at release.
        final_pose: (N, 7) mug pose when its outcome was decided [x, y, z, qx, qy, qz, qw]:
            where it came to rest, where it reached the ground, at the time limit;
            NaN for a start in collision.
        lowest_z: (N,) height of the mug's lowest point at the final pose [m] (NaN likewise).
        by_handle: (N,) bool, a success whose handle loop the hook passes through at
            the final pose (:func:`handle_threaded`); the other successes rest on the
            hook some other way (the bar inside the cup, wedged by the wall).
        settled: (N,) bool, came to rest above the ground before the time limit.
        time: (N,) simulated time at which the outcome was decided [s] (0 for a
            start in collision, the time limit for a mug still moving then).
    """

    success: np.ndarray
    start_collision_free: np.ndarray
    final_pose: np.ndarray
    lowest_z: np.ndarray
    by_handle: np.ndarray
    settled: np.ndarray
    time: np.ndarray


def hang_tests(mugs, hooks, mug_poses, *, config: HangSceneConfig | None = None) -> HangResult:
    """Drop N mugs next to N static hooks, as separate worlds of one model.

    Args:
        mugs: N mugs (MugShape or trimesh.Trimesh in the mug's own frame), or one for all.
        hooks: N hooks (HookShape or trimesh.Trimesh), static, in world coordinates
            (z up, ground plane z = 0), or one for all.
        mug_poses: (N, 7) SE(3) poses [x, y, z, qx, qy, qz, qw] placing each mug's own
            frame in the world; the mug is released at rest.
        config: :class:`HangSceneConfig`.

    Returns:
        :class:`HangResult`. A mug is held when it came to rest (see
        :class:`HangSceneConfig`) before ``config.settle_time`` with its lowest point
        above ``config.ground_clearance`` (the hook is the only other support) and
        within its own size of the hook's bounding box. ``by_handle`` is computed for
        :class:`~warp_sdf.sim.shapes.MugShape` / ``HookShape`` inputs (False for meshes).
    """
    cfg = _merge_config(config, HangSceneConfig)
    poses = np.asarray(mug_poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"mug_poses must have shape (N, 7), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("mug_poses must be finite")
    qn = np.linalg.norm(poses[:, 3:], axis=1)
    if np.any(qn < 1e-9):
        raise ValueError("mug_poses has a zero quaternion")
    poses = poses.copy()
    poses[:, 3:] /= qn[:, None]
    n = poses.shape[0]
    mug_list = _as_shape_list(mugs, n, "mugs")
    hook_list = _as_shape_list(hooks, n, "hooks")
    if cfg.rest_test and 0 < cfg.screen_time < cfg.settle_time:
        out = _hang_batch(mug_list, hook_list, poses, replace(cfg, settle_time=cfg.screen_time))
        redo = np.flatnonzero(out["open"])
        if len(redo):  # still moving at screen_time: from the start again, on their own, to the time limit
            again = _hang_batch([mug_list[i] for i in redo], [hook_list[i] for i in redo], poses[redo], cfg)
            for k, v in again.items():
                out[k][redo] = v
    else:
        out = _hang_batch(mug_list, hook_list, poses, cfg)
    return HangResult(success=out["success"], start_collision_free=out["start_free"], final_pose=out["final"],
                      lowest_z=out["lowest"], by_handle=out["by_handle"], settled=out["settled"], time=out["time"])


def _hang_batch(mug_list, hook_list, poses, cfg: HangSceneConfig) -> dict:
    """One batch of drop tests (:func:`hang_tests` without the screening): a dict of (N,) arrays."""
    import newton
    import warp as wp

    n = len(poses)
    identity = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])

    with wp.ScopedDevice(_DEVICE):
        # One template builder per (mug, hook) pair, replicated; the mug poses live in the state.
        groups: dict = {}
        for i in range(n):
            groups.setdefault((id(mug_list[i]), id(hook_list[i])), []).append(i)
        builder = newton.ModelBuilder()
        builder.rigid_gap = cfg.rigid_gap
        scfg = _shape_cfg(builder, cfg.friction, cfg.density, cfg.rigid_gap)
        models: dict = {}
        order = []
        hull_of = [None] * n
        for (mk, hk), idxs in groups.items():
            for obj in (mug_list[idxs[0]], hook_list[idxs[0]]):
                if id(obj) not in models:
                    models[id(obj)] = collision_model(obj, cfg.voxel_pitch)
            mprims = models[mk]
            hprims = models[hk]
            sub = newton.ModelBuilder()
            sub.rigid_gap = cfg.rigid_gap
            _add_primitives(sub, -1, hprims, scfg, offset=identity)
            b = sub.add_body(label="mug")
            _add_primitives(sub, b, mprims, scfg)
            builder.replicate(sub, len(idxs))
            order.extend(idxs)
            for i in idxs:
                hull_of[i] = mprims
        builder.add_ground_plane(cfg=scfg)
        model = builder.finalize(device=_DEVICE)
        # model world w (body w) holds input scene order[w]
        mug_body = np.empty(n, dtype=np.int64)
        mug_body[np.asarray(order)] = np.arange(n)
        shape_body = model.shape_body.numpy()
        is_mug_shape = np.full(model.shape_count, -1, dtype=np.int64)
        body_scene = np.asarray(order)
        is_mug_shape[shape_body >= 0] = body_scene[shape_body[shape_body >= 0]]
        mug_hulls = hull_of
        out = _simulate_drops(model, cfg, poses, mug_body, is_mug_shape, groups, mug_hulls,
                              max(_HANG_CONTACTS_MIN, n * _HANG_CONTACTS_PER_WORLD))
    final, final_speed, start_free, grounded = out["final"], out["speed"], out["start_free"], out["grounded"]
    settled = out["settled"]
    if cfg.skip_decided:
        # parked mugs: the pose at which their outcome was decided (NaN for starts in collision)
        decided = out["decided"]
        final[decided] = out["parked"][decided]
        final_speed[decided] = 0.0
    elif cfg.rest_test:
        final[settled] = out["parked"][settled]  # where it came to rest
        final_speed[settled] = 0.0
    final[~start_free] = np.nan
    finite = np.all(np.isfinite(final), axis=1)
    # Held: above the ground, and really on the hook: near it and not flying (a solver
    # blow-up can fling a mug upwards, which must not count as hanging). Per group of
    # worlds, which share one mug and one hook. lowest_z is NaN for a NaN pose.
    lowest = np.zeros(n)
    near = np.zeros(n, dtype=bool)
    for idxs in groups.values():
        lowest[idxs] = lowest_z(mug_hulls[idxs[0]], final[idxs])
        hlo, hhi = (np.asarray(b, dtype=np.float64) for b in hook_list[idxs[0]].bounds)
        mlo, mhi = (np.asarray(b, dtype=np.float64) for b in mug_list[idxs[0]].bounds)
        p = final[idxs, :3]
        gap = np.linalg.norm(np.maximum(np.maximum(hlo - p, p - hhi), 0.0), axis=1)
        near[idxs] = gap <= np.linalg.norm(mhi - mlo)
    # at rest; or, at the time limit (without a rest test: the end), still on the hook and not flying
    still = settled | (final_speed < cfg.max_final_speed)
    held = finite & (lowest > cfg.ground_clearance) & near & still & ~grounded
    success = held & start_free
    by_handle = np.zeros(n, dtype=bool)
    for idxs in groups.values():
        idxs = np.asarray(idxs)
        sel = idxs[success[idxs]]
        if len(sel):
            by_handle[sel] = handle_threaded(mug_list[sel[0]], hook_list[sel[0]], final[sel])
    return {"success": success, "start_free": start_free, "final": final, "lowest": lowest, "by_handle": by_handle,
            "settled": settled & start_free, "time": out["time"], "open": start_free & ~grounded & ~settled}


def handle_threaded(mug, hook, mug_poses) -> np.ndarray:
    """Whether the hook passes through the mug's handle loop, at each of ``mug_poses``.

    The loop is the handle's centre-line arc closed by the straight chord between its
    two ends, which lie in the middle of the body wall: a planar polygon in the
    mug's xz-plane (y = 0). The hook passes through it when a segment of the hook's
    centre line (post and bar polyline) crosses that plane inside the polygon. A
    hook cannot reach the polygon's interior elsewhere than through the hole
    without penetrating the handle's tube or the wall, so for non-penetrating
    poses this is the hole being threaded.

    Args:
        mug: :class:`~warp_sdf.sim.shapes.MugShape`.
        hook: :class:`~warp_sdf.sim.shapes.HookShape` (world frame).
        mug_poses: (N, 7) world poses of the mug's frame [x, y, z, qx, qy, qz, qw].
    Returns:
        (N,) bool (False for a NaN pose, and for inputs that are not shape objects).
    """
    from warp_sdf.sim.shapes import HookShape, MugShape

    q = np.atleast_2d(np.asarray(mug_poses, dtype=np.float64))
    out = np.zeros(len(q), dtype=bool)
    if not (isinstance(mug, MugShape) and isinstance(hook, HookShape)) or len(q) == 0:
        return out
    ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q[:, 3:], axis=1) > 1e-12)
    if not ok.any():
        return out
    loop = mug.handle_points(64)[:, [0, 2]]  # (K, 2) in (x, z); the chord back to the start closes it
    centre_line = [np.array([[0.0, 0.0, 0.0], [0.0, 0.0, hook.post_height]]), hook.bar_polyline()]
    qq = q[ok]
    R = _quat_matrix(qq[:, 3:] / np.linalg.norm(qq[:, 3:], axis=1, keepdims=True))  # (M, 3, 3) body -> world
    hit = np.zeros(len(qq), dtype=bool)
    for line in centre_line:
        body = np.einsum("mji,mkj->mki", R, line[None] - qq[:, None, :3])  # (M, K, 3): R^T (p - r)
        a, b = body[:, :-1], body[:, 1:]
        ya, yb = a[..., 1], b[..., 1]
        crosses = (ya > 0) != (yb > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = ya / (ya - yb)
            p = a + t[..., None] * (b - a)
        inside = _points_in_polygon(p[..., 0], p[..., 2], loop)
        hit |= np.any(crosses & inside, axis=1)
    out[np.flatnonzero(ok)] = hit
    return out


def _points_in_polygon(x: np.ndarray, y: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: whether points (x, y) (any shape) lie inside the closed polygon (K, 2)."""
    inside = np.zeros(np.shape(x), dtype=bool)
    k = len(poly)
    for i in range(k):
        x0, y0 = poly[i]
        x1, y1 = poly[(i + 1) % k]
        if y0 == y1:
            continue
        cond = (y0 > y) != (y1 > y)
        with np.errstate(invalid="ignore"):
            xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
            inside ^= cond & (x < xint)
    return inside


def hang_test(mug, hook, mug_pose, *, config: HangSceneConfig | None = None) -> bool:
    """Whether ``mug`` released at ``mug_pose`` hangs on the static ``hook``.

    Args:
        mug: MugShape or trimesh.Trimesh in the mug's own frame.
        hook: HookShape or trimesh.Trimesh, static, in world coordinates (ground z = 0).
        mug_pose: (7,) [x, y, z, qx, qy, qz, qw] of the mug's frame in the world.
        config: :class:`HangSceneConfig`.

    Returns:
        True when the start pose is collision-free and the mug is still held by the hook
        (lowest point above the ground clearance) after the settling time.
    """
    pose = np.asarray(mug_pose, dtype=np.float64)
    if pose.shape != (7,):
        raise ValueError(f"mug_pose must be a 7-vector [x, y, z, qx, qy, qz, qw], got shape {pose.shape}")
    return bool(hang_tests([mug], [hook], pose[None], config=config).success[0])
