"""Exact planar polygon geometry and argument checks shared by :mod:`~warp_sdf.sim.shapes` and
:mod:`~warp_sdf.sim.check` (numpy, float64, units m).

Polygons are (n, 2) vertex arrays of simple polygons (convex or not), either
orientation unless a function says otherwise. Triangulation is ear clipping;
intersections of two polygons are exact (triangle pairs clipped with
Sutherland-Hodgman, areas summed).
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

__all__ = [
    "positive",
    "as_polygon",
    "polygon_area",
    "polygon_centroid",
    "triangulate_polygon",
    "clip_convex_polygon",
    "polygon_intersection_area",
    "transform_polygon",
    "box_polygon",
    "box_signed_distance",
    "footprints_inside_box",
]


def positive(name: str, value, unit: str = "") -> float:
    """``value`` as a float, checked to be a positive finite number.

    Args:
        name: the argument's name, for the message.
        value: a real number (not a bool, not a string).
        unit: e.g. ``"m"``, shown in the message.
    Raises:
        TypeError: not a real number. ValueError: not finite or not above 0.
    """
    if isinstance(value, bool) or not isinstance(value, (Real, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number{f' [{unit}]' if unit else ''}, got {value!r}")
    return v


def as_polygon(poly, name: str = "poly") -> np.ndarray:
    """(n >= 3, 2) float64 vertices, finite; raises ValueError naming ``name`` otherwise."""
    p = np.asarray(poly, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"{name} must be an (n >= 3, 2) array of vertices [m], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} has non-finite vertices")
    return p


def polygon_area(poly) -> float:
    """Signed area (shoelace) [m^2]; positive for counter-clockwise vertices. ``poly``: (n, 2)."""
    p = np.asarray(poly, dtype=np.float64)
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def polygon_centroid(poly) -> np.ndarray:
    """(2,) area centroid of a simple polygon (either orientation) [m]."""
    p = as_polygon(poly)
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * cross.sum()
    if a == 0:
        raise ValueError("poly has zero area: no centroid")
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * a)


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def triangulate_polygon(poly, return_indices: bool = False, keep_all_vertices: bool = False) -> np.ndarray:
    """Triangles of a simple polygon (convex or not) by ear clipping.

    Repeated consecutive vertices are ignored. By default a collinear middle
    vertex is dropped (the area is unchanged), so such a vertex is in no
    triangle, and no triangle has zero area: what area computations want. With
    ``keep_all_vertices`` (for the caps of a closed prism mesh, whose side faces
    use every vertex) a vertex is an ear tip only when strictly convex by a
    margin of 1e-15, collinear vertices stay, and the last triangle is kept even
    when degenerate, so every vertex is in some triangle.

    Args:
        poly: (n, 2) vertices of a simple polygon, either orientation [m].
        return_indices: return vertex indices into ``poly`` instead of coordinates.
        keep_all_vertices: see above.
    Returns:
        (k, 3, 2) counter-clockwise triangles whose union is the polygon (k = n - 2
        without dropped vertices), or (k, 3) int64 indices into ``poly``.
    Raises:
        ValueError: the polygon is not simple (no ear found).
    """
    p_in = as_polygon(poly, "poly")
    keep = np.linalg.norm(p_in - np.roll(p_in, -1, axis=0), axis=1) > 1e-15
    orig = np.flatnonzero(keep)
    p = p_in[keep]
    if polygon_area(p) < 0:
        p, orig = p[::-1].copy(), orig[::-1].copy()
    idx = list(range(len(p)))
    tris: list[tuple[int, int, int]] = []
    guard = 0
    while len(idx) > 3 and guard < 10 * len(p) ** 2:
        guard += 1
        n = len(idx)
        for k in range(n):
            i0, i1, i2 = idx[(k - 1) % n], idx[k], idx[(k + 1) % n]
            a, b, c = p[i0], p[i1], p[i2]
            c_abc = _cross(a, b, c)
            if c_abc <= (1e-15 if keep_all_vertices else 0.0):  # reflex or collinear vertex: not an ear
                if not keep_all_vertices and c_abc == 0 and n > 3 and np.dot(b - a, c - b) > 0:
                    idx.pop(k)  # collinear middle vertex: drop it, area unchanged
                    break
                continue
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = p[j]
                if _cross(a, b, q) >= 0 and _cross(b, c, q) >= 0 and _cross(c, a, q) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            raise ValueError("poly is not a simple polygon (ear clipping found no ear)")
    if len(idx) == 3 and (keep_all_vertices or abs(polygon_area(p[idx])) > 0):
        tris.append(tuple(idx))
    t = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if return_indices:
        return orig[t]
    return p[t].reshape(-1, 3, 2)


def clip_convex_polygon(subject, clip) -> np.ndarray:
    """Sutherland-Hodgman: the part of ``subject`` inside the convex polygon ``clip``.

    Args:
        subject: (n, 2) polygon, convex for an exact result [m].
        clip: (m, 2) convex polygon, either orientation [m].
    Returns:
        (k, 2) vertices of the intersection, counter-clockwise (k = 0 when empty).
    """
    out = np.asarray(subject, dtype=np.float64)
    out = out if polygon_area(out) >= 0 else out[::-1].copy()
    c = as_polygon(clip, "clip")
    c = c if polygon_area(c) >= 0 else c[::-1].copy()
    for i in range(len(c)):
        if len(out) == 0:
            break
        a, b = c[i], c[(i + 1) % len(c)]
        edge = b - a
        # signed distance-like value: >= 0 inside (left of the ccw edge)
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])
        res = []
        n = len(out)
        for j in range(n):
            p, q = out[j], out[(j + 1) % n]
            sp, sq = side[j], side[(j + 1) % n]
            if sp >= 0:
                res.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                res.append(p + t * (q - p))
        out = np.asarray(res, dtype=np.float64).reshape(-1, 2)
    return out


def polygon_intersection_area(poly_a, poly_b) -> float:
    """Exact area of the intersection of two simple polygons [m^2].

    Both are triangulated; triangle pairs are clipped (each triangle is convex,
    so Sutherland-Hodgman is exact) and the areas summed. Cost O(n_a * n_b).
    """
    ta = triangulate_polygon(poly_a)
    tb = triangulate_polygon(poly_b)
    total = 0.0
    for t in ta:
        lo_t, hi_t = t.min(0), t.max(0)
        for s in tb:
            if np.any(s.max(0) < lo_t) or np.any(s.min(0) > hi_t):
                continue
            piece = clip_convex_polygon(t, s)
            if len(piece) >= 3:
                total += polygon_area(piece)
    return total


def transform_polygon(poly_body, pose) -> np.ndarray:
    """Body-frame vertices (n, 2) to world under SE(2) ``pose`` = [x, y, theta] [m, m, rad]."""
    p = as_polygon(poly_body, "poly_body")
    q = np.asarray(pose, dtype=np.float64)
    if q.shape != (3,):
        raise ValueError(f"pose must be an SE(2) [x, y, theta], got shape {q.shape}")
    c, s = math.cos(q[2]), math.sin(q[2])
    return p @ np.array([[c, s], [-s, c]]) + q[:2]


def box_polygon(center, half_extents, yaw: float = 0.0) -> np.ndarray:
    """(4, 2) counter-clockwise corners of the box with half sides ``half_extents`` along its own
    axes, turned by ``yaw`` and centred at ``center`` [m, rad]."""
    hx, hy = np.asarray(half_extents, dtype=np.float64).reshape(2)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return transform_polygon(local, [*np.asarray(center, dtype=np.float64).reshape(2), float(yaw)])


def box_signed_distance(center, half_extents, yaw: float, xy) -> np.ndarray:
    """Exact signed distance [m] of the points ``xy`` (n, 2) to that box's outline (negative inside)."""
    d = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - np.asarray(center, dtype=np.float64).reshape(2)
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.abs(np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])) \
        - np.asarray(half_extents, dtype=np.float64).reshape(2)
    return np.linalg.norm(np.maximum(local, 0.0), axis=1) + np.minimum(local.max(axis=1), 0.0)


def footprints_inside_box(pose, footprint, count, lo, hi) -> np.ndarray:
    """Whether each posed footprint lies wholly inside the axis-aligned box [lo, hi].

    A polygon is inside a box exactly when its vertices are (the box is convex).

    Args:
        pose: (N, 3) SE(2) poses [x, y, theta] [m, rad].
        footprint: (N, V, 2) body-frame vertices, padded (e.g. with NaN) beyond ``count`` [m].
        count: (N,) vertices used per footprint.
        lo, hi: (2,) box corners [m].
    Returns:
        (N,) bool.
    """
    q = np.asarray(pose, np.float64)
    f = np.asarray(footprint, np.float64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, s = np.cos(q[:, 2])[:, None], np.sin(q[:, 2])[:, None]
    wx = c * f[..., 0] - s * f[..., 1] + q[:, 0:1]
    wy = s * f[..., 0] + c * f[..., 1] + q[:, 1:2]
    used = np.arange(f.shape[1])[None, :] < np.asarray(count)[:, None]
    ok = (wx >= lo[0]) & (wx <= hi[0]) & (wy >= lo[1]) & (wy <= hi[1])
    return np.all(ok | ~used, axis=1)
