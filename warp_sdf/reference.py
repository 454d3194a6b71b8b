"""Plain-torch reference implementations of the kernel core, for tests and benchmarks.

Everything here is written with ordinary torch ops (``grid_sample``, ``sigmoid``,
``amin``, elementwise maths), independently of the Warp kernels in
:mod:`warp_sdf.kernels`, so that the two can be checked against each other. The
functions follow the dtype of their inputs; tests call them in float64.

Conventions are those of :mod:`warp_sdf.grid`: node-centred grids, SDFs indexed
``phi[..., i, j(, k)]`` with ``i`` along x, (bi/tri)linear interpolation between
nodes, and the extension ``phi(clamp(p)) + |p - clamp(p)|`` outside ``[lo, hi]``.
Poses are SE(2) ``[x, y, theta]`` on 2D grids and SE(3) ``[x, y, z, qx, qy, qz, qw]``
on 3D grids, and ``T(q)[phi](x) = phi(R(q)^T (x - r(q)))``.

Contents:

* functionals: :func:`transform_ref`, :func:`collision_ref`, :func:`goal_ref`,
  :func:`contact_ref` (plus :func:`sample_ref`, :func:`pose_points_ref`,
  :func:`default_sharpness`);
* analytic SDFs on arbitrary points: :func:`box_sdf_ref`, :func:`sphere_sdf_ref`,
  :func:`cylinder_sdf_ref`, :func:`capsule_sdf_ref`, :func:`torus_sdf_ref`,
  :func:`l_shape_sdf_ref` (exact, also inside), and :func:`grid_points3` to
  evaluate them on a grid (2D grids: the slice ``z = plane_z``);
* meshes: :func:`mesh_udf_ref` (brute-force exact distance to triangles) and
  :func:`mesh_winding_ref` (generalised winding number);
* seeded input builders shared by tests and benchmarks: :func:`make_grid`,
  :func:`make_inputs`, :func:`random_sdf`, :func:`random_poses`.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F

from warp_sdf.grid import Grid

__all__ = [
    "KernelInputs",
    "box_sdf_ref",
    "capsule_sdf_ref",
    "collision_ref",
    "contact_ref",
    "cylinder_sdf_ref",
    "default_sharpness",
    "goal_ref",
    "grid_points3",
    "l_shape_sdf_ref",
    "make_grid",
    "make_inputs",
    "mesh_udf_ref",
    "mesh_winding_ref",
    "pose_points_ref",
    "quat_to_matrix_ref",
    "random_poses",
    "random_sdf",
    "sample_ref",
    "se2_to_matrix_ref",
    "sphere_sdf_ref",
    "torus_sdf_ref",
    "transform_ref",
]


# --------------------------------------------------------------------------- poses
def se2_to_matrix_ref(theta: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of planar angles.

    Args:
        theta: ``(...)`` [rad].
    Returns:
        ``(..., 2, 2)``, ``R = [[cos, -sin], [sin, cos]]`` (counter-clockwise).
    """
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def quat_to_matrix_ref(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions in Warp's ``(qx, qy, qz, qw)`` order.

    The quaternion is normalised first (differentiably), so any non-zero
    4-vector is accepted.

    Args:
        quat: ``(..., 4)``.
    Returns:
        ``(..., 3, 3)``.
    """
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    x, y, z, w = quat.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _pose_parts(q: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation ``(..., dim)`` and rotation ``(..., dim, dim)`` of poses ``q``."""
    size = 3 if dim == 2 else 7
    if q.shape[-1:] != (size,):
        raise ValueError(f"q must have a last dimension of {size} on a {dim}D grid, got shape {tuple(q.shape)}")
    if dim == 2:
        return q[..., :2], se2_to_matrix_ref(q[..., 2])
    return q[..., :3], quat_to_matrix_ref(q[..., 3:])


def pose_points_ref(grid: Grid, q: torch.Tensor) -> torch.Tensor:
    """Body-frame sample points ``p = R(q)^T (x - r(q))`` of every grid node ``x``.

    Args:
        grid: the grid X.
        q: poses ``(*B, 3)`` (2D) or ``(*B, 7)`` (3D).
    Returns:
        ``(*B, *grid.shape, dim)`` [m], in ``q``'s dtype and device.
    """
    r, rot = _pose_parts(q, grid.dim)
    x_world = grid.points(device=q.device, dtype=q.dtype).reshape(-1, grid.dim)  # (N, d)
    batch = q.shape[:-1]
    # p_a = sum_b (x - r)_b R_ba: a batched (N, d) @ (d, d) product, no (N, d, d) temporaries
    diff = x_world - r[..., None, :]  # (*B, N, d)
    return torch.matmul(diff, rot).reshape(*batch, *grid.shape, grid.dim)


# --------------------------------------------------------------------------- sampling
def sample_ref(phi: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Interpolate grid SDFs at arbitrary points, with the out-of-grid extension.

    Inside ``[lo, hi]`` this is (bi/tri)linear interpolation of the node values;
    outside it is ``phi(clamp(p)) + |p - clamp(p)|``. Implemented with
    ``torch.nn.functional.grid_sample(align_corners=True)``: its coordinate
    ``(x, y, z)`` order addresses the tensor's last, second-last, third-last
    dims, whereas phi is indexed ``[i=x, j=y, k=z]``, so coordinates are flipped.

    Args:
        phi: ``(*Bphi, *grid.shape)``.
        grid: the grid the SDF is sampled on.
        points: ``(*Bp, *S, dim)`` world points [m], ``S`` any shape; the
            first ``len(Bphi)`` dims of ``points`` are its batch dims ``Bp``,
            which broadcast against ``Bphi``.
    Returns:
        ``(*broadcast(Bphi, Bp), *S)``.
    """
    g = grid.dim
    bphi = phi.shape[: phi.dim() - g]
    nb = len(bphi)
    bp, s_shape = points.shape[:nb], points.shape[nb:-1]
    batch = torch.broadcast_shapes(bphi, bp)
    n = math.prod(batch)
    m = math.prod(s_shape)
    lo = torch.tensor(grid.lo, dtype=points.dtype, device=points.device)
    hi = torch.tensor(grid.hi, dtype=points.dtype, device=points.device)
    pc = torch.clamp(points, min=lo, max=hi)
    outside = torch.linalg.vector_norm(points - pc, dim=-1)  # zero gradient at 0
    u = (pc - lo) / (hi - lo) * 2 - 1
    u = u.flip(-1)  # grid_sample wants (last dim, ..., first dim)
    if math.prod(bphi) == 1:
        # one SDF for the whole batch: sample all points from it in one call (no copies of phi)
        inp = phi.reshape(1, 1, *grid.shape)
        u = u.expand(*batch, *s_shape, g).reshape(1, *([1] * (g - 1)), n * m, g)
    else:
        inp = phi.expand(*batch, *grid.shape).reshape(n, 1, *grid.shape)
        u = u.expand(*batch, *s_shape, g).reshape(n, *([1] * (g - 1)), m, g)
    val = F.grid_sample(inp, u.to(phi.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    val = val.reshape(*batch, *s_shape)
    return val + outside.to(phi.dtype)


def transform_ref(phi: torch.Tensor, grid: Grid, q: torch.Tensor | None) -> torch.Tensor:
    """Reference ``T(q)[phi](x) = phi(R(q)^T (x - r(q)))`` on the nodes of ``grid``.

    The sample points are formed directly in ``grid_sample``'s normalised, flipped
    coordinates, ``u = x M + c`` with one batched matrix product (``M``, ``c`` fold
    the pose, the ``[lo, hi] -> [-1, 1]`` map and the axis flip), then clamped to
    ``[-1, 1]``; the extension adds the world length of ``u - clamp(u)``. This is
    :func:`sample_ref` at :func:`pose_points_ref` with fewer full-size temporaries
    (tests check the two agree).

    Args:
        phi: ``(*Bphi, *grid.shape)``.
        grid: the grid X (input and output).
        q: ``(*Bq, 3)`` SE(2) or ``(*Bq, 7)`` SE(3) poses; ``None`` is the identity.
    Returns:
        ``(*broadcast(Bphi, Bq), *grid.shape)`` in phi's dtype; differentiable in
        phi and q through torch autograd.
    """
    if q is None:
        return phi
    g = grid.dim
    bphi = phi.shape[: phi.dim() - g]
    batch = torch.broadcast_shapes(bphi, q.shape[:-1])
    n = math.prod(batch)
    q = q.to(phi.dtype).expand(*batch, q.shape[-1]).reshape(n, q.shape[-1])
    r, rot = _pose_parts(q, g)  # (n, d), (n, d, d)
    lo = torch.tensor(grid.lo, dtype=phi.dtype, device=phi.device)
    hi = torch.tensor(grid.hi, dtype=phi.dtype, device=phi.device)
    scale = 2 / (hi - lo)
    # u_a = s_a ((x - r) R)_a - s_a lo_a - 1, then reverse the axis order for grid_sample
    m = (rot * scale).flip(-1)
    c = ((-(r[:, None, :] @ rot)[:, 0, :] - lo) * scale - 1).flip(-1)
    x = grid.points(device=phi.device, dtype=phi.dtype).reshape(1, -1, g)
    u = torch.baddbmm(c[:, None, :], x.expand(n, -1, -1), m)  # (n, N, d)
    uc = u.clamp(-1, 1)
    outside = torch.linalg.vector_norm((u - uc) / scale.flip(-1), dim=-1)  # world length, zero grad at 0
    if math.prod(bphi) == 1:  # one SDF for the whole batch: one image, all points
        img = phi.reshape(1, 1, *grid.shape)
        uc = uc.reshape(1, *([1] * (g - 1)), -1, g)
    else:
        img = phi.expand(*batch, *grid.shape).reshape(n, 1, *grid.shape)
        uc = uc.reshape(n, *([1] * (g - 1)), -1, g)
    val = F.grid_sample(img, uc, mode="bilinear", padding_mode="border", align_corners=True)
    return (val.reshape(n, -1) + outside).reshape(*batch, *grid.shape)


def default_sharpness(grid: Grid) -> float:
    """Default sigmoid sharpness ``4 / min(grid.spacing)`` [1/m]."""
    return 4.0 / min(grid.spacing)


def _grid_dims(grid: Grid) -> tuple[int, ...]:
    return tuple(range(-grid.dim, 0))


def collision_ref(phi1, phi2, grid: Grid, sharpness=None, q1=None, q2=None) -> torch.Tensor:
    """Reference H_coll (eq. 7): ``cell_volume * sum_x sig(-a phi1'(x)) sig(-a phi2'(x))``.

    ``phi_i' = transform_ref(phi_i, grid, q_i)`` (``q_i = None``: phi_i itself).

    Returns:
        The broadcast batch shape (a 0-dim tensor without batch) [m^2 or m^3].
    """
    a = default_sharpness(grid) if sharpness is None else sharpness
    p1, p2 = transform_ref(phi1, grid, q1), transform_ref(phi2, grid, q2)
    return grid.cell_volume * (torch.sigmoid(-a * p1) * torch.sigmoid(-a * p2)).sum(_grid_dims(grid))


def goal_ref(phi1, phi_goal, grid: Grid, sharpness=None, q1=None, q2=None) -> torch.Tensor:
    """Reference H_g (eq. 8): ``cell_volume * sum_x sig(-a phi1'(x)) sig(a phi_goal'(x))``.

    The part of object 1 outside the goal region; ``q2`` poses the goal region.
    """
    a = default_sharpness(grid) if sharpness is None else sharpness
    p1, pg = transform_ref(phi1, grid, q1), transform_ref(phi_goal, grid, q2)
    return grid.cell_volume * (torch.sigmoid(-a * p1) * torch.sigmoid(a * pg)).sum(_grid_dims(grid))


def contact_ref(phi1, phi2, grid: Grid, q1=None, q2=None) -> torch.Tensor:
    """Reference H_PoC (eq. 9): ``min_x |phi1'(x)| + |phi2'(x)|`` over the grid nodes [m].

    A hard minimum (``torch.amin``): its gradient is that of the minimising node's
    term (split evenly between ties).
    """
    p1, p2 = transform_ref(phi1, grid, q1), transform_ref(phi2, grid, q2)
    return torch.amin(p1.abs() + p2.abs(), dim=_grid_dims(grid))


# --------------------------------------------------------------------------- analytic SDFs
def grid_points3(grid: Grid, plane_z: float = 0.0, device=None, dtype=torch.float64) -> torch.Tensor:
    """Grid nodes as 3D points ``(*grid.shape, 3)`` [m]; on 2D grids z = ``plane_z``."""
    pts = grid.points(device=device, dtype=dtype)
    if grid.dim == 3:
        return pts
    z = torch.full(pts.shape[:-1] + (1,), float(plane_z), device=device, dtype=dtype)
    return torch.cat([pts, z], -1)


def _box_from_offsets(d: torch.Tensor) -> torch.Tensor:
    """Exact box SDF from per-axis offsets ``d = |p| - half_extents``."""
    outside = torch.linalg.vector_norm(torch.clamp(d, min=0), dim=-1)
    inside = torch.clamp(d.amax(-1), max=0)
    return outside + inside


def box_sdf_ref(points: torch.Tensor, half_extents: Sequence[float]) -> torch.Tensor:
    """Exact SDF of the axis-aligned box ``[-h, h]`` centred at the origin.

    Uses the first ``len(half_extents)`` coordinates of ``points``: two half
    extents give the 2D rectangle (an infinite prism), three the 3D box.

    Args:
        points: ``(..., >= len(half_extents))`` [m].
        half_extents: 2 or 3 half side lengths [m].
    Returns:
        ``(...)`` [m].
    """
    h = torch.as_tensor(half_extents, dtype=points.dtype, device=points.device)
    return _box_from_offsets(points[..., : h.numel()].abs() - h)


def sphere_sdf_ref(points: torch.Tensor, radius: float) -> torch.Tensor:
    """SDF of a sphere (3D points; a circle if given 2D points) [m]."""
    return torch.linalg.vector_norm(points, dim=-1) - radius


def cylinder_sdf_ref(points: torch.Tensor, radius: float, half_height: float) -> torch.Tensor:
    """Exact SDF of the solid cylinder about the z axis, ``|z| <= half_height`` [m]."""
    rho = torch.linalg.vector_norm(points[..., :2], dim=-1)
    d = torch.stack([rho - radius, points[..., 2].abs() - half_height], -1)
    return _box_from_offsets(d)


def capsule_sdf_ref(points: torch.Tensor, radius: float, half_length: float) -> torch.Tensor:
    """SDF of the capsule around the segment ``[-half_length, half_length]`` on the x axis [m]."""
    x = torch.clamp(points[..., 0], -half_length, half_length)
    seg = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)
    return torch.linalg.vector_norm(points[..., :3] - seg, dim=-1) - radius


def torus_sdf_ref(points: torch.Tensor, major_radius: float, minor_radius: float) -> torch.Tensor:
    """SDF of the torus whose ring (radius ``major_radius``) lies in the xy plane around z [m]."""
    rho = torch.linalg.vector_norm(points[..., :2], dim=-1)
    return torch.sqrt((rho - major_radius) ** 2 + points[..., 2] ** 2) - minor_radius


def _segment_distance_2d(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = b - a
    t = torch.clamp(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return torch.linalg.vector_norm(p - (a + t[..., None] * ab), dim=-1)


def l_shape_sdf_ref(points: torch.Tensor, size: Sequence[float], thickness: float, height: float | None = None):
    """Exact SDF of the L-shape (union of two boxes), also exact inside.

    The L has outer side lengths ``size = (sx, sy)``, arm width ``thickness``, its
    outer corner at ``(-sx/2, -sy/2)``, one arm along +x (``[-sx/2, sx/2] x
    [-sy/2, -sy/2 + t]``) and one along +y (``[-sx/2, -sx/2 + t] x [-sy/2, sy/2]``).
    Without ``height`` it is the 2D shape (an infinite prism); with it, the prism
    ``|z| <= height / 2``.

    The unsigned distance is the distance to the six polygon edges (a plain
    ``min`` of the two box SDFs is exact only outside); the sign is that of the
    union.
    """
    sx, sy = float(size[0]), float(size[1])
    t = float(thickness)
    p = points[..., :2]
    dt, dev = points.dtype, points.device
    verts = torch.tensor(
        [[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, -sy / 2 + t], [-sx / 2 + t, -sy / 2 + t],
         [-sx / 2 + t, sy / 2], [-sx / 2, sy / 2]],
        dtype=dt, device=dev,
    )
    udf = torch.stack([_segment_distance_2d(p, verts[i], verts[(i + 1) % 6]) for i in range(6)], -1).amin(-1)
    arm_x = box_sdf_ref(p - torch.tensor([0.0, -sy / 2 + t / 2], dtype=dt, device=dev), (sx / 2, t / 2))
    arm_y = box_sdf_ref(p - torch.tensor([-sx / 2 + t / 2, 0.0], dtype=dt, device=dev), (t / 2, sy / 2))
    d2 = torch.where(torch.minimum(arm_x, arm_y) < 0, -udf, udf)
    if height is None:
        return d2
    return _box_from_offsets(torch.stack([d2, points[..., 2].abs() - height / 2], -1))


# --------------------------------------------------------------------------- meshes
def mesh_udf_ref(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """Brute-force exact unsigned distance from points to a triangle soup.

    For each triangle: the distance to its plane when the projection falls inside
    it, else the distance to its nearest edge. O(points x faces), for small tests.

    Args:
        points: ``(..., 3)`` [m].
        vertices: ``(V, 3)`` [m]; faces: ``(F, 3)`` int.
    Returns:
        ``(...)`` [m].
    """
    shape = points.shape[:-1]
    pts = points.reshape(-1, 3)
    tri = vertices[faces.long()].to(pts.dtype)  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = torch.linalg.cross(b - a, c - a)
    n_len = torch.linalg.vector_norm(n, dim=-1)
    good = n_len > 1e-300
    n_unit = n / torch.where(good, n_len, torch.ones_like(n_len))[:, None]
    out = []
    for s in range(0, pts.shape[0], chunk):
        p = pts[s : s + chunk, None, :]  # (M, 1, 3)
        dist_plane = ((p - a) * n_unit).sum(-1)  # (M, F)
        proj = p - dist_plane[..., None] * n_unit
        # inside test: same side of all three edges as the normal
        s0 = (torch.linalg.cross((b - a).expand_as(proj), proj - a) * n).sum(-1)
        s1 = (torch.linalg.cross((c - b).expand_as(proj), proj - b) * n).sum(-1)
        s2 = (torch.linalg.cross((a - c).expand_as(proj), proj - c) * n).sum(-1)
        inside = good & (s0 >= 0) & (s1 >= 0) & (s2 >= 0)

        def seg(u, v):
            uv = v - u
            t = torch.clamp(((p - u) * uv).sum(-1) / (uv * uv).sum(-1).clamp_min(1e-300), 0.0, 1.0)
            return torch.linalg.vector_norm(p - (u + t[..., None] * uv), dim=-1)

        d_edge = torch.minimum(torch.minimum(seg(a, b), seg(b, c)), seg(c, a))
        d = torch.where(inside, dist_plane.abs(), d_edge)
        out.append(d.amin(-1))
    return torch.cat(out).reshape(shape)


def mesh_winding_ref(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 1024):
    """Generalised winding number of a triangle soup at points (Van Oosterom-Strackee solid angles).

    ~1 inside a closed, outward-oriented mesh, ~0 outside; fractional near holes.
    Sensitive to face orientation (a flipped face counts negatively).
    """
    shape = points.shape[:-1]
    pts = points.reshape(-1, 3)
    tri = vertices[faces.long()].to(pts.dtype)
    out = []
    for s in range(0, pts.shape[0], chunk):
        p = pts[s : s + chunk, None, None, :]
        v = tri[None] - p  # (M, F, 3, 3)
        a, b, c = v[..., 0, :], v[..., 1, :], v[..., 2, :]
        la, lb, lc = (torch.linalg.vector_norm(x, dim=-1) for x in (a, b, c))
        num = (a * torch.linalg.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
        out.append((2 * torch.atan2(num, den)).sum(-1) / (4 * math.pi))
    return torch.cat(out).reshape(shape)


# --------------------------------------------------------------------------- input builders
class KernelInputs(NamedTuple):
    """Random inputs for the kernel core (see :func:`make_inputs`)."""

    grid: Grid
    phi1: torch.Tensor  #: ``(*phi_batch, *grid.shape)`` SDFs of random objects [m]
    phi2: torch.Tensor  #: ``(*phi_batch, *grid.shape)`` SDFs of other random objects [m]
    q1: torch.Tensor  #: ``(*batch, 3|7)`` random poses
    q2: torch.Tensor  #: ``(*batch, 3|7)`` random poses


def make_grid(grid_shape: Sequence[int], extent: float = 0.35, skew: bool = False) -> Grid:
    """A grid over ``[-extent, extent]^d``; ``skew=True`` makes it off-centre and
    non-cubic (different spacing per axis), which catches axis-order mistakes."""
    d = len(grid_shape)
    if not skew:
        return Grid(lo=(-extent,) * d, hi=(extent,) * d, shape=grid_shape)
    lo = tuple(-extent * (1.0 - 0.1 * i) for i in range(d))
    hi = tuple(extent * (1.0 + 0.15 * i) for i in range(d))
    return Grid(lo=lo, hi=hi, shape=grid_shape)


def random_sdf(grid: Grid, count: int, generator: torch.Generator, dtype=torch.float64, device=None) -> torch.Tensor:
    """SDFs of ``count`` random rounded boxes, each turned and shifted a little in its frame.

    Half extents are 10 % to 30 % of the grid's half width, so posed objects
    (see :func:`random_poses`) stay mostly inside the grid.

    Returns:
        ``(count, *grid.shape)``.
    """
    d = grid.dim
    half_width = min((h - l) / 2 for l, h in zip(grid.lo, grid.hi))
    x = grid.points(dtype=torch.float64)  # (*G, d); objects centred at the body origin
    out = torch.empty((count, *grid.shape), dtype=torch.float64)
    for n in range(count):
        he = (0.1 + 0.2 * torch.rand(d, generator=generator, dtype=torch.float64)) * half_width
        rounding = float(torch.rand((), generator=generator, dtype=torch.float64)) * 0.5 * float(he.min())
        offset = (torch.rand(d, generator=generator, dtype=torch.float64) - 0.5) * 0.1 * half_width
        if d == 2:
            rot = se2_to_matrix_ref(2 * math.pi * torch.rand((), generator=generator, dtype=torch.float64))
        else:
            rot = quat_to_matrix_ref(torch.randn(4, generator=generator, dtype=torch.float64))
        p = (x - offset) @ rot  # R^T (x - offset), row-vector form
        out[n] = _box_from_offsets(p.abs() - (he - rounding)) - rounding
    return out.to(device=device, dtype=dtype)


def random_poses(grid: Grid, batch: Sequence[int], generator: torch.Generator, dtype=torch.float64, device=None):
    """Random poses ``(*batch, 3|7)``: translations within the middle half of the grid,
    angles uniform in ``(-pi, pi]``, unit quaternions uniform on SO(3)."""
    d = grid.dim
    n = math.prod(batch)
    lo = torch.tensor(grid.lo, dtype=torch.float64)
    hi = torch.tensor(grid.hi, dtype=torch.float64)
    r = (lo + hi) / 2 + (torch.rand(n, d, generator=generator, dtype=torch.float64) - 0.5) * 0.5 * (hi - lo)
    if d == 2:
        rot = (2 * torch.rand(n, 1, generator=generator, dtype=torch.float64) - 1) * math.pi
    else:
        rot = torch.randn(n, 4, generator=generator, dtype=torch.float64)
        rot = rot / torch.linalg.vector_norm(rot, dim=-1, keepdim=True)
    return torch.cat([r, rot], -1).reshape(*batch, -1).to(device=device, dtype=dtype)


def make_inputs(
    grid_shape: Sequence[int],
    batch: Sequence[int] = (),
    seed: int = 0,
    dtype=torch.float64,
    device=None,
    phi_batch: Sequence[int] | None = None,
    extent: float = 0.35,
    skew: bool = False,
) -> KernelInputs:
    """Seeded random SDF batches and poses for tests and ``warp-sdf bench kernels``.

    Args:
        grid_shape: node counts, 2 or 3 entries.
        batch: batch shape of the poses ``q1``, ``q2``.
        seed: seed of the CPU ``torch.Generator`` everything is drawn from, so a
            call is repeatable bit for bit whatever the device.
        dtype, device: of the returned tensors.
        phi_batch: batch shape of ``phi1``, ``phi2`` (default: ``batch``; ``()``
            gives one SDF each, to pose with a batch of poses).
        extent: the grid is ``[-extent, extent]^d`` [m].
        skew: off-centre, non-cubic grid (see :func:`make_grid`).
    Returns:
        :class:`KernelInputs`.
    """
    batch = tuple(batch)
    phi_batch = batch if phi_batch is None else tuple(phi_batch)
    grid = make_grid(tuple(grid_shape), extent=extent, skew=skew)
    gen = torch.Generator().manual_seed(seed)
    count = math.prod(phi_batch)
    phi1 = random_sdf(grid, count, gen, dtype, device).reshape(*phi_batch, *grid.shape)
    phi2 = random_sdf(grid, count, gen, dtype, device).reshape(*phi_batch, *grid.shape)
    q1 = random_poses(grid, batch, gen, dtype, device)
    q2 = random_poses(grid, batch, gen, dtype, device)
    return KernelInputs(grid, phi1, phi2, q1, q2)
