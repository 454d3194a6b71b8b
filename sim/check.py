"""Plan checking: execute a plan in Newton and score it (paper Fig. 3 and Table 1 metrics).

* :func:`goal_coverage` is the exact pushing metric: the fraction of the
  object's planar footprint area inside the goal region, from the final pose,
  by polygon clipping (each polygon is cut into triangles by ear clipping, each
  triangle pair is clipped with Sutherland-Hodgman, areas are summed). No grid.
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
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "polygon_area",
    "triangulate_polygon",
    "clip_convex_polygon",
    "polygon_intersection_area",
    "transform_polygon",
    "goal_coverage",
    "check_push_plan",
    "check_hang_plan",
    "load_plan",
    "add_arguments",
    "run",
]


# ---------------------------------------------------------------------------- exact polygon geometry


def _as_polygon(poly, name: str) -> np.ndarray:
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


def _ccw(poly: np.ndarray) -> np.ndarray:
    return poly if polygon_area(poly) >= 0 else poly[::-1].copy()


def _drop_duplicates(poly: np.ndarray, eps: float = 1e-15) -> np.ndarray:
    keep = np.linalg.norm(poly - np.roll(poly, -1, axis=0), axis=1) > eps
    return poly[keep]


def triangulate_polygon(poly) -> np.ndarray:
    """Triangles of a simple polygon (convex or not) by ear clipping.

    Args:
        poly: (n, 2) vertices of a simple polygon, either orientation [m].
    Returns:
        (n - 2, 3, 2) counter-clockwise triangles whose union is the polygon.
    """
    p = _ccw(_drop_duplicates(_as_polygon(poly, "poly")))
    idx = list(range(len(p)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3 and guard < 10 * len(p) ** 2:
        guard += 1
        n = len(idx)
        for k in range(n):
            i0, i1, i2 = idx[(k - 1) % n], idx[k], idx[(k + 1) % n]
            a, b, c = p[i0], p[i1], p[i2]
            c_abc = cross(a, b, c)
            if c_abc <= 0:  # reflex or collinear vertex: not an ear
                if c_abc == 0 and n > 3 and np.dot(b - a, c - b) > 0:
                    idx.pop(k)  # collinear middle vertex: drop it, area unchanged
                    break
                continue
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = p[j]
                if cross(a, b, q) >= 0 and cross(b, c, q) >= 0 and cross(c, a, q) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append([a, b, c])
                idx.pop(k)
                break
        else:
            raise ValueError("poly is not a simple polygon (ear clipping found no ear)")
    if len(idx) == 3:
        tri = p[idx]
        if abs(polygon_area(tri)) > 0:
            tris.append(list(tri))
    return np.asarray(tris, dtype=np.float64).reshape(-1, 3, 2)


def clip_convex_polygon(subject, clip) -> np.ndarray:
    """Sutherland-Hodgman: the part of ``subject`` inside the convex polygon ``clip``.

    Args:
        subject: (n, 2) polygon, convex for an exact result [m].
        clip: (m, 2) convex polygon, either orientation [m].
    Returns:
        (k, 2) vertices of the intersection, counter-clockwise (k = 0 when empty).
    """
    out = _ccw(np.asarray(subject, dtype=np.float64))
    c = _ccw(_as_polygon(clip, "clip"))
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
    p = _as_polygon(poly_body, "poly_body")
    q = np.asarray(pose, dtype=np.float64)
    if q.shape != (3,):
        raise ValueError(f"pose must be an SE(2) [x, y, theta], got shape {q.shape}")
    c, s = math.cos(q[2]), math.sin(q[2])
    return p @ np.array([[c, s], [-s, c]]) + q[:2]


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
