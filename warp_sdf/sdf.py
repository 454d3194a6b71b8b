"""SDFs of analytic shapes and of triangle meshes, sampled at the nodes of a grid.

All shapes are given in their own (body) frame, centred at the origin; pose
them with :func:`warp_sdf.transform`. On a 2D grid a 3D shape is evaluated on
the plane ``z = plane_z`` (the paper evaluates 3D SDFs on a 2D table grid);
2D shapes (a box with two half-extents, the L-shape without a height) are
prisms of infinite height, whose slice is the 2D SDF.

Sign: negative inside, zero on the surface, positive outside.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from warp_sdf import _warp
from warp_sdf.grid import Grid

__all__ = [
    "sdf_box",
    "sdf_sphere",
    "sdf_cylinder",
    "sdf_capsule",
    "sdf_torus",
    "sdf_l_shape",
    "sdf_union",
    "sdf_intersection",
    "sdf_difference",
    "sdf_mesh",
    "grid_points_3d",
]


def grid_points_3d(grid: Grid, plane_z: float = 0.0, device=None, dtype=torch.float32) -> torch.Tensor:
    """Node coordinates as 3D points ``(*grid.shape, 3)`` [m]; a 2D grid lies on ``z = plane_z``."""
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a warp_sdf.Grid, got {type(grid).__name__}")
    p = grid.points(device=device, dtype=dtype)
    if grid.dim == 2:
        if not math.isfinite(float(plane_z)):
            raise ValueError(f"plane_z must be finite, got {plane_z!r}")
        p = torch.cat([p, torch.full_like(p[..., :1], float(plane_z))], dim=-1)
    return p


def _positive(name, values, count=None):
    try:
        vals = [float(v) for v in np.atleast_1d(np.asarray(values, dtype=float))]
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or a sequence of numbers, got {values!r}") from None
    if count is not None and len(vals) not in count:
        raise ValueError(f"{name} must have {' or '.join(map(str, count))} entries, got {len(vals)}")
    if not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"{name} must be positive and finite, got {values!r}")
    return vals


def _box_sdf(p: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    d = p.abs() - half
    outside = torch.linalg.vector_norm(torch.clamp(d, min=0.0), dim=-1)
    inside = torch.clamp(d.amax(dim=-1), max=0.0)
    return outside + inside


def sdf_box(grid: Grid, half_extents, plane_z: float = 0.0, device=None, dtype=torch.float32) -> torch.Tensor:
    """Exact SDF of an axis-aligned box centred at the origin.

    Args:
        half_extents: 2 entries (2D grid only: a box prism) or 3 entries [m].
    Returns:
        ``grid.shape`` tensor [m].
    """
    half = _positive("half_extents", half_extents, (2, 3))
    if len(half) == 2:
        if grid.dim != 2:
            raise ValueError("half_extents needs 3 entries on a 3D grid")
        p = grid.points(device=device, dtype=torch.float64)
    else:
        p = grid_points_3d(grid, plane_z, device, torch.float64)
    return _box_sdf(p, torch.tensor(half, dtype=torch.float64, device=p.device)).to(dtype)


def sdf_sphere(grid: Grid, radius, plane_z: float = 0.0, device=None, dtype=torch.float32) -> torch.Tensor:
    """SDF of a sphere of ``radius`` [m] at the origin (a disc on a 2D grid at plane_z = 0)."""
    (r,) = _positive("radius", radius, (1,))
    p = grid_points_3d(grid, plane_z, device, torch.float64)
    return (torch.linalg.vector_norm(p, dim=-1) - r).to(dtype)


def sdf_cylinder(grid: Grid, radius, half_height, plane_z: float = 0.0, device=None, dtype=torch.float32):
    """SDF of a solid cylinder along z, centred at the origin [m]."""
    (r,) = _positive("radius", radius, (1,))
    (hh,) = _positive("half_height", half_height, (1,))
    p = grid_points_3d(grid, plane_z, device, torch.float64)
    d = torch.stack([torch.linalg.vector_norm(p[..., :2], dim=-1) - r, p[..., 2].abs() - hh], dim=-1)
    return (torch.linalg.vector_norm(torch.clamp(d, min=0.0), dim=-1) + torch.clamp(d.amax(-1), max=0.0)).to(dtype)


def sdf_capsule(grid: Grid, radius, half_length, plane_z: float = 0.0, device=None, dtype=torch.float32):
    """SDF of a capsule: the points within ``radius`` of the segment x in [-half_length, half_length]."""
    (r,) = _positive("radius", radius, (1,))
    (hl,) = _positive("half_length", half_length, (1,))
    p = grid_points_3d(grid, plane_z, device, torch.float64)
    q = p.clone()
    q[..., 0] = p[..., 0] - torch.clamp(p[..., 0], -hl, hl)
    return (torch.linalg.vector_norm(q, dim=-1) - r).to(dtype)


def sdf_torus(grid: Grid, major_radius, minor_radius, plane_z: float = 0.0, device=None, dtype=torch.float32):
    """SDF of a torus: a ring of tube radius ``minor_radius`` around the z axis at ``major_radius`` [m]."""
    (R,) = _positive("major_radius", major_radius, (1,))
    (r,) = _positive("minor_radius", minor_radius, (1,))
    p = grid_points_3d(grid, plane_z, device, torch.float64)
    q = torch.stack([torch.linalg.vector_norm(p[..., :2], dim=-1) - R, p[..., 2]], dim=-1)
    return (torch.linalg.vector_norm(q, dim=-1) - r).to(dtype)


def sdf_l_shape(grid: Grid, size, thickness, height=None, plane_z: float = 0.0, device=None, dtype=torch.float32):
    """SDF of an L-shape, the union of two boxes.

    The L spans ``[-sx/2, sx/2] x [-sy/2, sy/2]`` with its outer corner at
    ``(-sx/2, -sy/2)``: one arm of width ``thickness`` along +x at the bottom, one
    along +y on the left. ``height`` makes it a 3D prism ``|z| <= height/2``;
    without it, it is a 2D shape (2D grids only).

    Args:
        size: ``(sx, sy)`` outer side lengths [m].
        thickness: arm width [m], below both side lengths.
    """
    sx, sy = _positive("size", size, (2,))
    (t,) = _positive("thickness", thickness, (1,))
    if t >= min(sx, sy):
        raise ValueError(f"thickness must be below both side lengths, got thickness={t}, size={(sx, sy)}")
    if height is None:
        if grid.dim != 2:
            raise ValueError("height is required for an L-shape on a 3D grid")
        p = grid.points(device=device, dtype=torch.float64)
        hz = []
    else:
        (hgt,) = _positive("height", height, (1,))
        p = grid_points_3d(grid, plane_z, device, torch.float64)
        hz = [hgt / 2]
    centre_a = torch.tensor([0.0, -sy / 2 + t / 2] + [0.0] * len(hz), dtype=torch.float64, device=p.device)
    half_a = torch.tensor([sx / 2, t / 2] + hz, dtype=torch.float64, device=p.device)
    centre_b = torch.tensor([-sx / 2 + t / 2, 0.0] + [0.0] * len(hz), dtype=torch.float64, device=p.device)
    half_b = torch.tensor([t / 2, sy / 2] + hz, dtype=torch.float64, device=p.device)
    return sdf_union(_box_sdf(p - centre_a, half_a), _box_sdf(p - centre_b, half_b)).to(dtype)


def sdf_union(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Union: ``min(a, b)`` (exact outside, a bound inside)."""
    return torch.minimum(a, b)


def sdf_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection: ``max(a, b)``."""
    return torch.maximum(a, b)


def sdf_difference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` minus ``b``: ``max(a, -b)``."""
    return torch.maximum(a, -b)


def sdf_mesh(grid: Grid, mesh, plane_z: float = 0.0, device=None, dtype=torch.float32) -> torch.Tensor:
    """SDF of a triangle mesh at the grid nodes: exact distance, robust sign.

    The distance is the exact Euclidean distance to the nearest triangle (Warp
    BVH closest-point query). The sign comes from the generalised winding
    number (Warp's fast winding number), which stays right for meshes that are
    not watertight (open seams, holes: the inside stays inside away from the
    hole) and for several bodies; inconsistent face winding is repaired first
    (vertices welded, then trimesh's per-component winding fix and outward
    orientation, cavities of nested closed bodies facing inwards), since a
    winding number needs consistently oriented faces. One Warp launch over all
    points. No gradient (a mesh is input data, not a network output).

    Args:
        mesh: ``trimesh.Trimesh`` in the body frame [m], at least one triangle.
        plane_z: the slice plane on a 2D grid [m].
    Returns:
        ``grid.shape`` tensor [m].
    """
    try:
        import trimesh
    except ImportError as e:  # pragma: no cover
        raise ImportError("sdf_mesh needs trimesh") from e
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError("mesh is empty (no faces)")
    if not np.isfinite(mesh.vertices).all():
        raise ValueError("mesh has NaN or infinite vertices")
    points = grid_points_3d(grid, plane_z, device="cpu", dtype=torch.float32).reshape(-1, 3)
    dist = mesh_sdf_at_points(mesh, points.numpy(), device=str(device) if device is not None else "cpu")
    out = torch.from_numpy(dist).reshape(grid.shape).to(dtype)
    return out.to(device) if device is not None else out


def _oriented(mesh):
    """Copy of the mesh with consistent, outward winding per connected body."""
    import trimesh

    m = mesh.copy()
    # A triangle soup (no shared vertices) has no adjacency to orient by: weld first.
    m.merge_vertices()
    m.remove_unreferenced_vertices()
    parts = m.split(only_watertight=False, repair=False)
    if len(parts) == 0:
        return m
    fixed = []
    for part in parts:
        trimesh.repair.fix_winding(part)
        # outward first: a body with negative signed volume is inside-out
        if part.volume < 0:
            part.invert()
        fixed.append(part)
    # A body nested inside an odd number of others bounds a cavity: its faces point inwards.
    if len(fixed) > 1:
        closed = [p for p in fixed if p.is_watertight]
        for part in fixed:
            probe = part.vertices[:1] + 1e-9
            depth = sum(
                1 for other in closed if other is not part and other.volume > part.volume and bool(other.contains(probe)[0])
            )
            if depth % 2 == 1:
                part.invert()
    return trimesh.util.concatenate(fixed) if len(fixed) > 1 else fixed[0]


def mesh_sdf_at_points(mesh, points: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Signed distance of a trimesh mesh at ``(M, 3)`` points [m], float32 ``(M,)``."""
    w = _warp.wp()
    K = _warp.kernels()
    m = _oriented(mesh)
    wmesh = w.Mesh(
        points=w.array(np.asarray(m.vertices, dtype=np.float32), dtype=w.vec3, device=device),
        indices=w.array(np.asarray(m.faces, dtype=np.int32).reshape(-1), dtype=w.int32, device=device),
        support_winding_number=True,
    )
    pts = w.array(np.ascontiguousarray(points, dtype=np.float32), dtype=w.vec3, device=device)
    out = w.zeros(len(points), dtype=w.float32, device=device)
    extent = float(np.linalg.norm(np.ptp(np.vstack([m.vertices, points]), axis=0))) * 2.0 + 1.0
    w.launch(K.mesh_sdf_kernel, dim=len(points), inputs=[wmesh.id, pts, extent, out], device=device)
    return out.numpy()
