"""End-to-end: Adam on a box's pose through ``transform`` + ``collision`` / ``goal``
moves it out of an obstacle and into a goal region.

Success is judged with sharp (large-sharpness) float64 reference functionals, not
with the loss the optimiser saw: at the end the box overlaps the obstacle by less
than 1 % of its area (volume) and less than 2 % of it lies outside the goal.
"""

from __future__ import annotations

import math

import pytest
import torch

import warp_sdf as ws
from warp_sdf import reference as R


def _op(name):
    """The public op ``ws.<name>``; a missing one fails the test (a removed API must not pass as a skip)."""
    return getattr(ws, name)


def _box(grid, he, centre):
    pts = grid.points(dtype=torch.float64) - torch.tensor(centre, dtype=torch.float64)
    return R.box_sdf_ref(pts, he)


def _functionals(path):
    """(collision(phi, obstacle, grid, a, q), goal(phi, region, grid, a, q)) for a path."""
    if path == "ref":
        return (
            lambda p, o, g, a, q: R.collision_ref(p, o, g, sharpness=a, q1=q),
            lambda p, r, g, a, q: R.goal_ref(p, r, g, sharpness=a, q1=q),
        )
    transform, collision, goal = _op("transform"), _op("collision"), _op("goal")
    if path == "fused":
        return (
            lambda p, o, g, a, q: collision(p, o, g, sharpness=a, q1=q),
            lambda p, r, g, a, q: goal(p, r, g, sharpness=a, q1=q),
        )
    return (
        lambda p, o, g, a, q: collision(transform(p, g, q), o, g, sharpness=a),
        lambda p, r, g, a, q: goal(transform(p, g, q), r, g, sharpness=a),
    )


def _optimise(grid, phi_box, obstacle, region, q0, path, device, steps, lr):
    coll, goal = _functionals(path)
    dtype = torch.float64 if path == "ref" else torch.float32
    phi_box, obstacle, region = (t.to(device, dtype) for t in (phi_box, obstacle, region))
    q = q0.clone().to(device, dtype).requires_grad_(True)
    a = 1.5 / min(grid.spacing)  # soft enough that the goal pulls from afar
    opt = torch.optim.Adam([q], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss = (coll(phi_box, obstacle, grid, a, q) + goal(phi_box, region, grid, a, q)) / grid.cell_volume
        loss.backward()
        opt.step()
    return q.detach().double().cpu()


def _judge(grid, phi_box, obstacle, region, q, volume):
    sharp = 20.0 / min(grid.spacing)
    c = float(R.collision_ref(phi_box, obstacle, grid, sharpness=sharp, q1=q))
    g = float(R.goal_ref(phi_box, region, grid, sharpness=sharp, q1=q))
    return c / volume, g / volume


@pytest.mark.parametrize("path", ["fused", "unfused", "ref"])
def test_adam_moves_box_out_of_collision_into_goal_2d(device, path):
    grid = ws.Grid(lo=(-0.3, -0.3), hi=(0.3, 0.3), shape=(64, 64))
    he = (0.05, 0.03)
    phi_box = _box(grid, he, (0.0, 0.0))
    obstacle = _box(grid, (0.05, 0.05), (-0.03, -0.03))
    region = _box(grid, (0.1, 0.1), (0.12, 0.06))
    q0 = torch.tensor([0.0, 0.0, 0.4], dtype=torch.float64)
    area = 4 * he[0] * he[1]
    c0, g0 = _judge(grid, phi_box, obstacle, region, q0, area)
    assert c0 > 0.2 and g0 > 0.3  # starts in collision and mostly outside the goal
    q = _optimise(grid, phi_box, obstacle, region, q0, path, device, steps=150, lr=0.01)
    c, g = _judge(grid, phi_box, obstacle, region, q, area)
    assert c < 0.01 and g < 0.02, (q.tolist(), c, g)


def test_adam_moves_box_out_of_collision_into_goal_3d(device):
    grid = ws.Grid(lo=(-0.25,) * 3, hi=(0.25,) * 3, shape=(28, 28, 28))
    he = (0.06, 0.04, 0.03)
    phi_box = _box(grid, he, (0.0, 0.0, 0.0))
    obstacle = _box(grid, (0.05, 0.05, 0.05), (-0.04, -0.03, 0.0))
    region = _box(grid, (0.11, 0.1, 0.09), (0.09, 0.07, 0.02))
    ang = 0.3
    q0 = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, math.sin(ang / 2), math.cos(ang / 2)], dtype=torch.float64)
    volume = 8 * he[0] * he[1] * he[2]
    c0, g0 = _judge(grid, phi_box, obstacle, region, q0, volume)
    assert c0 > 0.2 and g0 > 0.3
    q = _optimise(grid, phi_box, obstacle, region, q0, "fused", device, steps=120, lr=0.01)
    c, g = _judge(grid, phi_box, obstacle, region, q, volume)
    assert c < 0.01 and g < 0.02, (q.tolist(), c, g)
