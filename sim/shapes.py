"""Procedural shapes for the two tasks: pushed objects, pushers, goal regions, mugs and hooks.

Every shape is a frozen dataclass of its parameters (SI units) with

- ``mesh()``: a watertight, outward-oriented :class:`trimesh.Trimesh` in the shape's
  own frame (z up), built once and cached;
- ``primitives``: the collision model, a tuple of :class:`Primitive` (boxes, spheres,
  capsules, cylinders, convex prisms) with body-frame poses, that the Newton scenes
  in :mod:`warp_sdf.sim.scenes` use instead of the mesh. It keeps a mug handle's
  hole open, which a single convex hull would fill;
- ``sdf(grid)``: the body-frame SDF sampled on a :class:`warp_sdf.Grid`, computed by
  the kernel core (:func:`warp_sdf.sdf_mesh`; on a 2D grid the 3D SDF on the plane
  ``z = plane_z``).

Pushed objects also carry their planar ``footprint`` (an (N, 2) counter-clockwise
simple polygon) and ``convex_parts`` (non-overlapping convex polygons whose union is
the footprint), for exact goal coverage (:func:`warp_sdf.sim.check.goal_coverage`).

Frames:
    - Pushed objects (:class:`PushShape`): origin at the footprint's area centroid,
      z from ``-height/2`` to ``+height/2`` (so the plane z = 0 cuts the prism's
      middle and the 2D SDF is the footprint's SDF).
    - Mugs (:class:`MugShape`): origin on the body axis at half the body height, the
      opening towards +z, the handle towards +x (in the xz-plane).
    - Hooks (:class:`HookShape`): given in world coordinates; the post stands on the
      ground plane z = 0 at the origin and the bar points towards +x.

Mug and hook meshes are iso-surfaces (Warp's marching cubes on the CPU) of analytic
CSG fields (:meth:`MugShape.sdf_points`, :meth:`HookShape.sdf_points`), so each is a
single closed manifold without a boolean-mesh library; prisms are extruded directly.

Sampling is seeded: every ``sample_*`` takes an ``int`` seed or a
:class:`numpy.random.Generator` and is deterministic for a given seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from warp_sdf.sim.geometry import polygon_area, polygon_centroid, positive, triangulate_polygon

__all__ = [
    "Primitive",
    "PushShape",
    "GoalRegion",
    "MugShape",
    "HookShape",
    "PUSH_KINDS",
    "PUSH_OOD_KINDS",
    "HOOK_FAMILIES",
    "PUSH_SIDE_RANGE",
    "PUSHER_RADIUS_RANGE",
    "GOAL_HALF_EXTENT",
    "sample_push_shape",
    "sample_pusher_radius",
    "goal_region",
    "sample_mug",
    "sample_hook",
    "box_shape",
    "l_shape",
    "capsule_between",
]

# In-distribution pushed objects (paper sec. 7.2) and out-of-distribution shapes (sec. 7.2.5).
PUSH_KINDS = ("box", "l_shape")
PUSH_OOD_KINDS = ("t_shape", "pentagon", "star")
HOOK_FAMILIES = ("straight", "angled", "curved")

#: Side lengths of boxes and L-shape bounding boxes [m]. With the 140 x 140 task grid over
#: [-0.35, 0.35]^2 (5 mm nodes) the smallest side spans 8 nodes.
PUSH_SIDE_RANGE = (0.04, 0.12)
#: Object heights [m]; taller than the pusher diameter so the sphere pushes below the
#: object's centre of mass and never rides over it.
PUSH_HEIGHT_RANGE = (0.05, 0.08)
#: Spherical pusher radii [m].
PUSHER_RADIUS_RANGE = (0.01, 0.025)
#: Half side of the square goal region [m]: a 0.12 m square (the largest object) fits at
#: any yaw up to about 13 degrees, an L-shape of the same bounding box likewise, so the
#: goal is "barely large enough" for the largest objects (paper sec. 7.2.3).
GOAL_HALF_EXTENT = 0.075


def _rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, (int, np.integer)):
        return np.random.default_rng(seed)
    raise TypeError(f"seed must be an int, None or a numpy.random.Generator, got {type(seed).__name__}")


# ============================================================================ primitives


def _quat_from_z(direction) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) rotating the local +z axis onto ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    c = float(d[2])
    if c > 1.0 - 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    if c < -1.0 + 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    axis = np.cross([0.0, 0.0, 1.0], d)
    axis /= np.linalg.norm(axis)
    half = 0.5 * math.acos(max(-1.0, min(1.0, c)))
    s = math.sin(half)
    return (float(axis[0] * s), float(axis[1] * s), float(axis[2] * s), math.cos(half))


def _quat_z(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(0.5 * angle), math.cos(0.5 * angle))


@dataclass(frozen=True, eq=False)
class Primitive:
    """One convex collision primitive in a body frame.

    Attributes:
        kind: ``"box"`` (params: half extents hx, hy, hz), ``"sphere"`` (radius),
            ``"capsule"`` (radius, half_height of the segment, along local z),
            ``"cylinder"`` (radius, half_height, along local z) or ``"convex"``
            (no params; ``vertices`` (V, 3) in the primitive frame).
        pose: (7,) body-frame pose [x, y, z, qx, qy, qz, qw] [m].
        params: the sizes above [m].
        vertices: (V, 3) vertices of a convex primitive [m], else None.
    """

    kind: str
    pose: tuple[float, ...]
    params: tuple[float, ...] = ()
    vertices: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in ("box", "sphere", "capsule", "cylinder", "convex"):
            raise ValueError(f"kind must be box, sphere, capsule, cylinder or convex, got {self.kind!r}")
        if len(self.pose) != 7:
            raise ValueError(f"pose must be a 7-vector [x, y, z, qx, qy, qz, qw], got {len(self.pose)} entries")
        if self.kind == "convex" and (self.vertices is None or np.asarray(self.vertices).shape[-1] != 3):
            raise ValueError("a convex primitive needs vertices of shape (V, 3)")


def capsule_between(p0, p1, radius: float) -> Primitive:
    """A capsule whose segment runs from ``p0`` to ``p1`` (body frame, [m]) with ``radius`` [m]."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length < 1e-9:
        return Primitive("sphere", tuple(float(v) for v in p0) + (0.0, 0.0, 0.0, 1.0), (float(radius),))
    mid = 0.5 * (p0 + p1)
    return Primitive("capsule", tuple(float(v) for v in mid) + _quat_from_z(d), (float(radius), 0.5 * length))


# ============================================================================ prisms (pushing)


def _extrude(poly: np.ndarray, height: float):
    """Watertight prism over the CCW polygon ``poly`` (N, 2), z in [-height/2, height/2]."""
    import trimesh

    n = len(poly)
    h = 0.5 * height
    verts = np.concatenate(
        [np.column_stack([poly, np.full(n, -h)]), np.column_stack([poly, np.full(n, h)])]
    )
    cap = triangulate_polygon(poly, return_indices=True, keep_all_vertices=True)
    faces = [cap + n, cap[:, ::-1]]
    i = np.arange(n)
    j = (i + 1) % n
    faces.append(np.column_stack([i, j, j + n]))
    faces.append(np.column_stack([i, j + n, i + n]))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=True)
    return mesh


def _prism_primitive(part: np.ndarray, height: float) -> Primitive:
    """A convex prism over the convex polygon ``part`` as a box when it is an axis-aligned rectangle."""
    lo, hi = part.min(0), part.max(0)
    is_rect = len(part) == 4 and np.isclose(abs(polygon_area(part)), np.prod(hi - lo), rtol=1e-9, atol=1e-15)
    if is_rect:
        c = 0.5 * (lo + hi)
        he = 0.5 * (hi - lo)
        return Primitive("box", (float(c[0]), float(c[1]), 0.0, 0.0, 0.0, 0.0, 1.0),
                         (float(he[0]), float(he[1]), 0.5 * height))
    h = 0.5 * height
    verts = np.concatenate([np.column_stack([part, np.full(len(part), -h)]),
                            np.column_stack([part, np.full(len(part), h)])])
    return Primitive("convex", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), (), verts)


@dataclass(frozen=True, eq=False)
class PushShape:
    """A pushed object: a vertical prism over a planar footprint.

    Attributes:
        kind: one of :data:`PUSH_KINDS` or :data:`PUSH_OOD_KINDS`.
        params: the generating parameters (side lengths etc.) [m].
        footprint: (N, 2) counter-clockwise simple polygon in the body frame [m].
        convex_parts: non-overlapping convex polygons (each (M, 2), CCW) whose union
            is the footprint [m].
        height: prism height [m].
    """

    kind: str
    params: dict
    footprint: np.ndarray
    convex_parts: tuple
    height: float
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def area(self) -> float:
        """Footprint area [m^2]."""
        return polygon_area(self.footprint)

    @property
    def radius(self) -> float:
        """Largest distance of a footprint vertex from the body origin [m]."""
        return float(np.linalg.norm(self.footprint, axis=1).max())

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        """Collision model: one box or convex prism per convex part."""
        if "prims" not in self._cache:
            self._cache["prims"] = tuple(_prism_primitive(p, self.height) for p in self.convex_parts)
        return self._cache["prims"]

    def mesh(self):
        """Watertight prism mesh in the body frame (z in [-height/2, height/2])."""
        if "mesh" not in self._cache:
            self._cache["mesh"] = _extrude(self.footprint, self.height)
        return self._cache["mesh"]

    def sdf(self, grid, plane_z: float = 0.0, device: str | None = None):
        """Body-frame SDF on ``grid`` [m] via :func:`warp_sdf.sdf_mesh`.

        Args:
            grid: a 2D grid (the 3D SDF on the plane ``z = plane_z``) or a 3D grid.
            plane_z: height of the 2D slice in the body frame [m]; 0 is mid-height.
            device: torch / Warp device name; the kernel core's default when None.

        Returns:
            torch tensor of ``grid.shape``.
        """
        return _sdf_of_mesh(grid, self.mesh(), plane_z, device)

    def to_dict(self) -> dict:
        """Plain parameters for storage (kind, params, height, footprint)."""
        return {"kind": self.kind, "params": dict(self.params), "height": self.height,
                "footprint": self.footprint.tolist()}


def _sdf_of_mesh(grid, mesh, plane_z, device):
    import warp_sdf

    kwargs = {}
    if device is not None:
        kwargs["device"] = device
    if grid.dim == 2:
        kwargs["plane_z"] = float(plane_z)
    return warp_sdf.sdf_mesh(grid, mesh, **kwargs)


def _make_push_shape(kind: str, params: dict, polygon: np.ndarray, parts: Sequence[np.ndarray],
                     height: float) -> PushShape:
    polygon = np.asarray(polygon, dtype=np.float64)
    if polygon_area(polygon) < 0:
        polygon = polygon[::-1].copy()
    c = polygon_centroid(polygon)
    parts_c = []
    for p in parts:
        p = np.asarray(p, dtype=np.float64) - c
        parts_c.append(p if polygon_area(p) > 0 else p[::-1].copy())
    return PushShape(kind=kind, params=params, footprint=polygon - c, convex_parts=tuple(parts_c),
                     height=float(height))


def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def box_shape(size_x: float, size_y: float, height: float = 0.06) -> PushShape:
    """A box of footprint ``size_x`` x ``size_y`` and ``height`` [m], centred."""
    sx, sy, h = positive("size_x", size_x, "m"), positive("size_y", size_y, "m"), positive("height", height, "m")
    r = _rect(-sx / 2, -sy / 2, sx / 2, sy / 2)
    return _make_push_shape("box", {"size_x": sx, "size_y": sy}, r, [r], h)


def l_shape(size_x: float, size_y: float, arm_x: float, arm_y: float, height: float = 0.06) -> PushShape:
    """An L-shape: the union of the boxes [0, size_x] x [0, arm_y] and [0, arm_x] x [0, size_y].

    Args:
        size_x, size_y: bounding box [m].
        arm_x: thickness of the vertical arm (< size_x) [m].
        arm_y: thickness of the horizontal arm (< size_y) [m].
        height: prism height [m].
    """
    sx, sy = positive("size_x", size_x, "m"), positive("size_y", size_y, "m")
    ax, ay, h = positive("arm_x", arm_x, "m"), positive("arm_y", arm_y, "m"), positive("height", height, "m")
    if ax >= sx or ay >= sy:
        raise ValueError(f"arm_x < size_x and arm_y < size_y required, got arm_x={ax}, size_x={sx}, "
                         f"arm_y={ay}, size_y={sy}")
    poly = np.array([[0, 0], [sx, 0], [sx, ay], [ax, ay], [ax, sy], [0, sy]], dtype=np.float64)
    parts = [_rect(0, 0, sx, ay), _rect(0, ay, ax, sy)]
    return _make_push_shape("l_shape", {"size_x": sx, "size_y": sy, "arm_x": ax, "arm_y": ay}, poly, parts, h)


def _t_shape(width: float, stem_length: float, bar_thickness: float, stem_thickness: float,
             height: float) -> PushShape:
    w, sl, bt, st = width, stem_length, bar_thickness, stem_thickness
    x0, x1 = -st / 2, st / 2
    poly = np.array([[x0, 0], [x1, 0], [x1, sl], [w / 2, sl], [w / 2, sl + bt], [-w / 2, sl + bt],
                     [-w / 2, sl], [x0, sl]], dtype=np.float64)
    parts = [_rect(x0, 0, x1, sl), _rect(-w / 2, sl, w / 2, sl + bt)]
    return _make_push_shape("t_shape", {"width": w, "stem_length": sl, "bar_thickness": bt,
                                        "stem_thickness": st}, poly, parts, height)


def _regular_polygon(n: int, radius: float, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def _star(outer: float, inner: float, height: float) -> PushShape:
    """Five-pointed star (non-convex): a pentagon core plus five triangular points."""
    a_out = np.pi / 2 + 2 * np.pi * np.arange(5) / 5
    a_in = a_out + np.pi / 5
    tips = np.column_stack([outer * np.cos(a_out), outer * np.sin(a_out)])
    valleys = np.column_stack([inner * np.cos(a_in), inner * np.sin(a_in)])
    poly = np.empty((10, 2))
    poly[0::2], poly[1::2] = tips, valleys
    parts = [valleys.copy()]
    for k in range(5):
        parts.append(np.stack([valleys[k - 1], tips[k], valleys[k]]))
    return _make_push_shape("star", {"outer_radius": outer, "inner_radius": inner}, poly, parts, height)


def sample_push_shape(seed=None, kind: str | None = None) -> PushShape:
    """Draw a pushed object.

    Args:
        seed: int seed or numpy Generator.
        kind: ``"box"``, ``"l_shape"`` (in distribution; None picks one of them with
            equal probability) or an out-of-distribution kind ``"t_shape"``,
            ``"pentagon"``, ``"star"``.

    Returns:
        A :class:`PushShape`; sides in :data:`PUSH_SIDE_RANGE`, height in
        ``PUSH_HEIGHT_RANGE``.
    """
    rng = _rng(seed)
    if kind is None:
        kind = PUSH_KINDS[int(rng.integers(len(PUSH_KINDS)))]
    lo, hi = PUSH_SIDE_RANGE
    height = float(rng.uniform(*PUSH_HEIGHT_RANGE))
    if kind == "box":
        sx, sy = rng.uniform(lo, hi, size=2)
        return box_shape(float(sx), float(sy), height)
    if kind == "l_shape":
        sx, sy = rng.uniform(max(lo, 0.06), hi, size=2)
        ax = float(rng.uniform(0.3, 0.6) * sx)
        ay = float(rng.uniform(0.3, 0.6) * sy)
        return l_shape(float(sx), float(sy), max(ax, 0.02), max(ay, 0.02), height)
    if kind == "t_shape":
        w = float(rng.uniform(0.07, hi))
        sl = float(rng.uniform(0.03, 0.07))
        bt = float(rng.uniform(0.02, 0.035))
        st = float(rng.uniform(0.02, 0.035))
        return _t_shape(w, sl, bt, st, height)
    if kind == "pentagon":
        r = float(rng.uniform(0.03, 0.06))
        poly = _regular_polygon(5, r, np.pi / 2)
        return _make_push_shape("pentagon", {"circumradius": r}, poly, [poly], height)
    if kind == "star":
        outer = float(rng.uniform(0.045, 0.065))
        inner = float(rng.uniform(0.45, 0.6) * outer)
        return _star(outer, inner, height)
    raise ValueError(f"kind must be one of {PUSH_KINDS + PUSH_OOD_KINDS} or None, got {kind!r}")


def sample_pusher_radius(seed=None) -> float:
    """Draw a spherical pusher radius [m] uniformly in :data:`PUSHER_RADIUS_RANGE`."""
    return float(_rng(seed).uniform(*PUSHER_RADIUS_RANGE))


@dataclass(frozen=True)
class GoalRegion:
    """A square goal region on the table (world frame).

    Attributes:
        center: (x, y) [m].
        half_extent: half side [m].
    """

    center: tuple[float, float]
    half_extent: float = GOAL_HALF_EXTENT

    @property
    def polygon(self) -> np.ndarray:
        """(4, 2) counter-clockwise corners in the world [m]."""
        cx, cy = self.center
        h = self.half_extent
        return _rect(cx - h, cy - h, cx + h, cy + h)

    def contains(self, shape: PushShape, pose) -> bool:
        """Whether ``shape`` at planar ``pose`` (x, y, theta) lies entirely inside the goal."""
        x, y, th = (float(v) for v in pose)
        c, s = math.cos(th), math.sin(th)
        pts = shape.footprint @ np.array([[c, s], [-s, c]]) + np.array([x, y])
        return bool(np.all(np.abs(pts - np.asarray(self.center)) <= self.half_extent + 1e-12))

    def sdf(self, grid, device: str | None = None):
        """The goal's SDF on a 2D ``grid`` via :func:`warp_sdf.sdf_box` (torch tensor, grid.shape)."""
        import warp_sdf

        if grid.dim != 2:
            raise ValueError(f"grid must be 2D for a goal region, got a {grid.dim}D grid")
        kwargs = {} if device is None else {"device": device}
        # sdf_box is centred at the origin: evaluate it on the grid shifted by -center,
        # which is exact (no resampling)
        c = np.asarray(self.center, dtype=np.float64)
        shifted = type(grid)(lo=np.asarray(grid.lo) - c, hi=np.asarray(grid.hi) - c, shape=grid.shape)
        return warp_sdf.sdf_box(shifted, half_extents=(self.half_extent, self.half_extent), **kwargs)


def goal_region(seed=None, *, center=None, half_extent: float = GOAL_HALF_EXTENT,
                table_half_extent: float = 0.35) -> GoalRegion:
    """A square goal region large enough for every in-distribution object.

    Args:
        seed: int seed or Generator; used only when ``center`` is None.
        center: (x, y) [m]; drawn uniformly so the goal lies inside the table with a
            margin of one goal half-side when None.
        half_extent: half side of the square [m].
        table_half_extent: half side of the table / task grid [m].

    Returns:
        A :class:`GoalRegion`.
    """
    h = positive("half_extent", half_extent, "m")
    t = positive("table_half_extent", table_half_extent, "m")
    if center is None:
        lim = t - 2 * h
        if lim <= 0:
            raise ValueError(f"table_half_extent={t} too small for a goal of half_extent={h}")
        c = _rng(seed).uniform(-lim, lim, size=2)
        center = (float(c[0]), float(c[1]))
    else:
        center = tuple(float(v) for v in center)
        if len(center) != 2:
            raise ValueError(f"center must be (x, y), got {center!r}")
    return GoalRegion(center=center, half_extent=h)


# ============================================================================ analytic SDFs (numpy, [m])


def _sd_segment(p: np.ndarray, a, b, r: float) -> np.ndarray:
    """Signed distance (..., ) from points p (..., 3) to a capsule from a to b of radius r."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1) - r


def _sd_cylinder_z(p: np.ndarray, radius: float, z0: float, z1: float) -> np.ndarray:
    """Exact SDF of the solid cylinder rho <= radius, z0 <= z <= z1."""
    rho = np.hypot(p[..., 0], p[..., 1])
    dr = rho - radius
    zc, hz = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    dz = np.abs(p[..., 2] - zc) - hz
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


def _sd_arc_tube_xz(p: np.ndarray, center, arc_radius: float, half_angle: float, tube_radius: float):
    """SDF of a tube of radius ``tube_radius`` around a circular arc in the plane y = center_y.

    The arc has centre ``center``, radius ``arc_radius`` and spans angles
    [-half_angle, half_angle] measured from +x towards +z.
    """
    q = p - np.asarray(center, dtype=np.float64)
    ang = np.arctan2(q[..., 2], q[..., 0])
    rho = np.hypot(q[..., 0], q[..., 2])
    d_circle = np.hypot(rho - arc_radius, q[..., 1])
    ends = []
    for s in (-1.0, 1.0):
        e = np.array([arc_radius * math.cos(half_angle), 0.0, s * arc_radius * math.sin(half_angle)])
        ends.append(np.linalg.norm(q - e, axis=-1))
    d_end = np.minimum(*ends)
    d = np.where(np.abs(ang) <= half_angle, d_circle, d_end)
    return d - tube_radius


def _iso_mesh(sdf_fn, lo, hi, spacing: float):
    """Watertight mesh of the zero level set of ``sdf_fn`` over the box [lo, hi] (marching cubes)."""
    import trimesh
    import warp as wp
    import warp.geometry  # noqa: F401  (registers IsoSurfaceMarchingCubes)

    lo = np.asarray(lo, dtype=np.float64) - 2 * spacing
    hi = np.asarray(hi, dtype=np.float64) + 2 * spacing
    n = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 4)
    hi = lo + (n - 1) * spacing
    axes = [np.linspace(lo[i], hi[i], n[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    field_np = sdf_fn(pts).astype(np.float32)
    # Close the surface at the box boundary even where the shape touches it.
    field_np[[0, -1], :, :] = np.abs(field_np[[0, -1], :, :]) + spacing
    field_np[:, [0, -1], :] = np.abs(field_np[:, [0, -1], :]) + spacing
    field_np[:, :, [0, -1]] = np.abs(field_np[:, :, [0, -1]]) + spacing
    with wp.ScopedDevice("cpu"):
        f = wp.array(field_np, dtype=wp.float32, device="cpu")
        verts, idx = wp.geometry.IsoSurfaceMarchingCubes.extract(
            f, 0.0, lower=tuple(float(v) for v in lo), upper=tuple(float(v) for v in hi))
        v, i = verts.numpy().astype(np.float64), idx.numpy().reshape(-1, 3)
    mesh = trimesh.Trimesh(v, i, process=True)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


# ============================================================================ mugs


@dataclass(frozen=True, eq=False)
class MugShape:
    """A mug: a hollow cylindrical body with a bottom, and a handle that is a torus section.

    Body frame: origin on the axis at half the body height, opening towards +z,
    handle in the xz-plane towards +x.

    Attributes:
        body_radius: outer radius of the body [m].
        body_height: height of the body [m].
        wall_thickness: thickness of wall and bottom [m].
        handle_arc_radius: radius of the handle's centre-line arc [m].
        handle_tube_radius: radius of the handle's tube [m].
        handle_half_angle: half the angle the arc spans [rad]; the arc's ends sit in
            the middle of the wall.
        handle_height: height of the arc's centre above the body origin [m].
    """

    body_radius: float
    body_height: float
    wall_thickness: float
    handle_arc_radius: float
    handle_tube_radius: float
    handle_half_angle: float
    handle_height: float
    wall_segments: int = 16
    handle_segments: int = 8
    mesh_spacing: float = 0.0015
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        for name in ("body_radius", "body_height", "wall_thickness", "handle_arc_radius", "handle_tube_radius"):
            positive(name, getattr(self, name), "m")
        if self.wall_thickness >= self.body_radius:
            raise ValueError(f"wall_thickness must be below body_radius, got {self.wall_thickness} >= {self.body_radius}")
        if not 0 < self.handle_half_angle < math.pi:
            raise ValueError(f"handle_half_angle must be in (0, pi) [rad], got {self.handle_half_angle}")
        # the handle must be a loop with a hole, attached to the body
        if self.handle_tube_radius >= self.handle_arc_radius:
            raise ValueError(f"handle_tube_radius must be below handle_arc_radius (else the handle has no hole), "
                             f"got {self.handle_tube_radius} >= {self.handle_arc_radius}")
        reach = self.handle_arc_radius * math.sin(self.handle_half_angle)
        if abs(self.handle_height) + reach > 0.5 * self.body_height + 1e-12:
            raise ValueError(f"the handle's ends (handle_height {self.handle_height} +- {reach:.4f} m) must lie on the "
                             f"body (|z| <= body_height / 2 = {0.5 * self.body_height})")
        if self.hole_width <= 0:
            raise ValueError(f"the handle encloses no hole (inner width {self.hole_width:.4f} m): increase "
                             "handle_arc_radius or handle_half_angle, or thin the tube or the wall")

    # -- geometry ------------------------------------------------------------
    @property
    def hole_width(self) -> float:
        """Width of the handle's hole along x at the handle's height: from the body's outer
        wall to the arc's inner edge [m] (the widest disk through it has at most this
        diameter, so a bar thicker than this cannot thread the handle)."""
        a, r, w = self.handle_arc_radius, self.handle_tube_radius, self.wall_thickness
        return a * (1.0 - math.cos(self.handle_half_angle)) - r - 0.5 * w

    @property
    def handle_center(self) -> np.ndarray:
        """Centre of the handle arc in the body frame [m] (x, 0, z)."""
        r_mid = self.body_radius - 0.5 * self.wall_thickness
        x = r_mid - self.handle_arc_radius * math.cos(self.handle_half_angle)
        return np.array([x, 0.0, self.handle_height])

    def handle_points(self, count: int | None = None) -> np.ndarray:
        """(count + 1, 3) points along the handle's centre line, end to end [m]."""
        count = self.handle_segments if count is None else int(count)
        a = np.linspace(-self.handle_half_angle, self.handle_half_angle, count + 1)
        c = self.handle_center
        return np.column_stack([c[0] + self.handle_arc_radius * np.cos(a), np.zeros_like(a),
                                c[2] + self.handle_arc_radius * np.sin(a)])

    def sdf_points(self, points) -> np.ndarray:
        """Analytic CSG field of the mug at body-frame ``points`` (..., 3) [m].

        Its zero level set is the mug's surface exactly and its sign is exact; as a CSG of
        min / max it bounds the distance from below away from the surface (the mesh SDF
        from :meth:`sdf` is the true distance)."""
        p = np.asarray(points, dtype=np.float64)
        h2, w = 0.5 * self.body_height, self.wall_thickness
        outer = _sd_cylinder_z(p, self.body_radius, -h2, h2)
        inner = _sd_cylinder_z(p, self.body_radius - w, -h2 + w, h2 + 10 * w)
        body = np.maximum(outer, -inner)
        handle = _sd_arc_tube_xz(p, self.handle_center, self.handle_arc_radius, self.handle_half_angle,
                                 self.handle_tube_radius)
        # the handle's ends stop at the inner wall: nothing pokes into the cup
        rho = np.hypot(p[..., 0], p[..., 1])
        handle = np.maximum(handle, (self.body_radius - w) - rho)
        return np.minimum(body, handle)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds of the mug in the body frame [m]."""
        hp = self.handle_points(64)
        r = self.handle_tube_radius
        lo = np.minimum([-self.body_radius, -self.body_radius, -0.5 * self.body_height], hp.min(0) - r)
        hi = np.maximum([self.body_radius, self.body_radius, 0.5 * self.body_height], hp.max(0) + r)
        return np.stack([lo, hi])

    def mesh(self):
        """Watertight mesh (marching cubes of :meth:`sdf_points` at ``mesh_spacing``)."""
        if "mesh" not in self._cache:
            b = self.bounds
            self._cache["mesh"] = _iso_mesh(self.sdf_points, b[0], b[1], self.mesh_spacing)
        return self._cache["mesh"]

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        """Collision model: a bottom disk, a ring of wall boxes and a chain of handle capsules."""
        if "prims" in self._cache:
            return self._cache["prims"]
        R, H, w = self.body_radius, self.body_height, self.wall_thickness
        prims = [Primitive("cylinder", (0.0, 0.0, -0.5 * H + 0.5 * w, 0.0, 0.0, 0.0, 1.0), (R, 0.5 * w))]
        n = self.wall_segments
        r_mid = R - 0.5 * w
        half_tan = R * math.tan(math.pi / n)  # outer faces tangent to the outer circle, no gaps
        wall_h2 = 0.5 * (H - w)
        zc = 0.5 * w
        for k in range(n):
            a = 2 * math.pi * k / n
            q = _quat_z(a)
            prims.append(Primitive("box", (r_mid * math.cos(a), r_mid * math.sin(a), zc) + q,
                                   (0.5 * w, half_tan, wall_h2)))
        pts = self.handle_points()
        for k in range(len(pts) - 1):
            prims.append(capsule_between(pts[k], pts[k + 1], self.handle_tube_radius))
        self._cache["prims"] = tuple(prims)
        return self._cache["prims"]

    def sdf(self, grid, plane_z: float = 0.0, device: str | None = None):
        """Body-frame SDF on ``grid`` via :func:`warp_sdf.sdf_mesh` (torch tensor, grid.shape)."""
        return _sdf_of_mesh(grid, self.mesh(), plane_z, device)

    def to_dict(self) -> dict:
        """Plain parameters for storage."""
        return {k: getattr(self, k) for k in ("body_radius", "body_height", "wall_thickness", "handle_arc_radius",
                                              "handle_tube_radius", "handle_half_angle", "handle_height")}


def sample_mug(seed=None) -> MugShape:
    """Draw a mug: body radius 3-4.5 cm, height 7-11 cm, wall 4-7 mm, handle arc 2.2-3.5 cm,
    handle tube 4-6.5 mm, half angle 70-110 deg, handle centre anywhere it fits on the body."""
    rng = _rng(seed)
    R = float(rng.uniform(0.03, 0.045))
    H = float(rng.uniform(0.07, 0.11))
    w = float(rng.uniform(0.004, 0.007))
    a = float(rng.uniform(0.022, 0.035))
    r = float(rng.uniform(0.004, 0.0065))
    half = float(np.deg2rad(rng.uniform(70.0, 110.0)))
    extent = a * math.sin(half) + r
    room = max(0.5 * H - extent - 0.003, 0.0)
    zc = float(rng.uniform(-room, room))
    if extent > 0.5 * H - 0.003:  # the handle is taller than the body allows: shrink the arc
        a = (0.5 * H - 0.003 - r) / max(math.sin(half), 1e-6)
        zc = 0.0
    return MugShape(R, H, w, a, r, half, zc)


# ============================================================================ hooks


@dataclass(frozen=True, eq=False)
class HookShape:
    """A hook in world coordinates: a vertical post on the ground and a bar.

    The post is a capsule of ``post_radius`` from (0, 0, 0) to (0, 0, post_height)
    (cut at the ground in the mesh). The bar leaves the post at height ``bar_height``
    towards +x, elevated by ``bar_tilt`` above the horizontal. Families:

    - ``"straight"``: one straight bar of ``bar_length``;
    - ``"angled"``: a straight bar of ``bar_length`` then a tip of ``tip_length``
      bent up by a further ``tip_angle``;
    - ``"curved"``: the bar is a circular arc of length ``bar_length`` whose
      direction turns upwards by ``tip_angle`` in total (a J-hook).

    Attributes:
        family: one of :data:`HOOK_FAMILIES`.
        post_height, post_radius, bar_height, bar_length, bar_radius: [m].
        bar_tilt, tip_angle: [rad].
        tip_length: [m] (angled family only).
    """

    family: str
    post_height: float
    post_radius: float
    bar_height: float
    bar_length: float
    bar_radius: float
    bar_tilt: float
    tip_angle: float = 0.0
    tip_length: float = 0.0
    curve_segments: int = 6
    mesh_spacing: float = 0.0015
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        if self.family not in HOOK_FAMILIES:
            raise ValueError(f"family must be one of {HOOK_FAMILIES}, got {self.family!r}")
        for name in ("post_height", "post_radius", "bar_height", "bar_length", "bar_radius"):
            positive(name, getattr(self, name), "m")
        if self.bar_height > self.post_height:
            raise ValueError(f"bar_height must not exceed post_height, got {self.bar_height} > {self.post_height}")

    def bar_polyline(self) -> np.ndarray:
        """(K, 3) points of the bar's centre line from the post axis to the tip [m]."""
        start = np.array([0.0, 0.0, self.bar_height])
        d0 = np.array([math.cos(self.bar_tilt), 0.0, math.sin(self.bar_tilt)])
        if self.family == "straight":
            return np.stack([start, start + self.bar_length * d0])
        if self.family == "angled":
            kink = start + self.bar_length * d0
            a = self.bar_tilt + self.tip_angle
            return np.stack([start, kink, kink + self.tip_length * np.array([math.cos(a), 0.0, math.sin(a)])])
        # curved: the direction turns linearly with arc length
        n = self.curve_segments
        pts = [start]
        ds = self.bar_length / n
        for k in range(n):
            a = self.bar_tilt + self.tip_angle * (k + 0.5) / n
            pts.append(pts[-1] + ds * np.array([math.cos(a), 0.0, math.sin(a)]))
        return np.stack(pts)

    @property
    def tip(self) -> np.ndarray:
        """End of the bar's centre line [m]."""
        return self.bar_polyline()[-1]

    def sdf_points(self, points) -> np.ndarray:
        """Analytic SDF of the hook (world frame) at ``points`` (..., 3) [m]; the post is cut at z = 0."""
        p = np.asarray(points, dtype=np.float64)
        post = _sd_segment(p, (0, 0, 0), (0, 0, self.post_height), self.post_radius)
        post = np.maximum(post, -p[..., 2])
        d = post
        pl = self.bar_polyline()
        for k in range(len(pl) - 1):
            d = np.minimum(d, _sd_segment(p, pl[k], pl[k + 1], self.bar_radius))
        return d

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds [m]."""
        pl = self.bar_polyline()
        lo = np.minimum([-self.post_radius, -self.post_radius, 0.0], pl.min(0) - self.bar_radius)
        hi = np.maximum([self.post_radius, self.post_radius, self.post_height + self.post_radius],
                        pl.max(0) + self.bar_radius)
        return np.stack([lo, hi])

    def mesh(self):
        """Watertight mesh in world coordinates (marching cubes of :meth:`sdf_points`)."""
        if "mesh" not in self._cache:
            b = self.bounds
            self._cache["mesh"] = _iso_mesh(self.sdf_points, b[0], b[1], self.mesh_spacing)
        return self._cache["mesh"]

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        """Collision model (world frame): the post capsule and one capsule per bar segment."""
        if "prims" not in self._cache:
            prims = [capsule_between((0, 0, 0), (0, 0, self.post_height), self.post_radius)]
            pl = self.bar_polyline()
            for k in range(len(pl) - 1):
                prims.append(capsule_between(pl[k], pl[k + 1], self.bar_radius))
            self._cache["prims"] = tuple(prims)
        return self._cache["prims"]

    def pose_region(self, margin: float = 0.06) -> np.ndarray:
        """(2, 3) box X around the bar in which mug positions are sampled [m]."""
        pl = self.bar_polyline()
        lo = pl.min(0) - margin
        hi = pl.max(0) + margin
        lo[0] = max(lo[0], self.post_radius)
        return np.stack([lo, hi])

    def sdf(self, grid, plane_z: float = 0.0, device: str | None = None):
        """World-frame SDF on ``grid`` via :func:`warp_sdf.sdf_mesh` (torch tensor, grid.shape)."""
        return _sdf_of_mesh(grid, self.mesh(), plane_z, device)

    def to_dict(self) -> dict:
        """Plain parameters for storage."""
        return {k: getattr(self, k) for k in ("family", "post_height", "post_radius", "bar_height", "bar_length",
                                              "bar_radius", "bar_tilt", "tip_angle", "tip_length")}


def sample_hook(seed=None, family: str | None = None) -> HookShape:
    """Draw a hook: post 28-40 cm high, radius 8-15 mm; bar 2-6 cm below the top, 8-16 cm long,
    radius 3-7 mm, tilted up 0-30 deg; angled tips 3-5 cm bent up 30-60 deg; curved bars
    turning up 45-100 deg.

    Args:
        seed: int seed or Generator.
        family: one of :data:`HOOK_FAMILIES`, or None for a uniform choice.
    """
    rng = _rng(seed)
    if family is None:
        family = HOOK_FAMILIES[int(rng.integers(len(HOOK_FAMILIES)))]
    if family not in HOOK_FAMILIES:
        raise ValueError(f"family must be one of {HOOK_FAMILIES} or None, got {family!r}")
    post_h = float(rng.uniform(0.28, 0.40))
    post_r = float(rng.uniform(0.008, 0.015))
    bar_h = float(post_h - rng.uniform(0.02, 0.06))
    bar_len = float(rng.uniform(0.08, 0.16))
    bar_r = float(rng.uniform(0.003, 0.007))
    tilt = float(np.deg2rad(rng.uniform(0.0, 30.0)))
    tip_angle, tip_len = 0.0, 0.0
    if family == "angled":
        tip_angle = float(np.deg2rad(rng.uniform(30.0, 60.0)))
        tip_len = float(rng.uniform(0.03, 0.05))
    elif family == "curved":
        tip_angle = float(np.deg2rad(rng.uniform(45.0, 100.0)))
    return HookShape(family, post_h, post_r, bar_h, bar_len, bar_r, tilt, tip_angle, tip_len)
