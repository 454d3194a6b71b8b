"""The trajectory-problem layer on its own: SE(3) poses with per-problem base poses (the
mug-hanging layout: one pose per restart), analytic terms, the solver's batch."""

from __future__ import annotations

import torch

import warp_sdf as ws
from warp_sdf.planning.problem import Body, TrajectoryProblem, collision_term, compose_se3, goal_term
from warp_sdf.planning.solver import SolverConfig


def _shifted(grid, centre):
    """The same node layout with the origin moved to ``-centre`` (to place an SDF primitive at ``centre``)."""
    c = torch.tensor(centre, dtype=torch.float64)
    return ws.Grid(tuple((torch.tensor(grid.lo) - c).tolist()), tuple((torch.tensor(grid.hi) - c).tolist()), grid.shape)


def test_se3_restarts_move_a_box_into_a_goal_clear_of_an_obstacle():
    torch.set_num_threads(1)
    g = ws.Grid((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2), (28, 28, 28))
    box = ws.sdf_box(g, half_extents=(0.04, 0.025, 0.02))
    goal = ws.sdf_box(_shifted(g, (-0.02, 0.0, 0.0)), half_extents=(0.06, 0.06, 0.06))
    ball = ws.sdf_sphere(g, radius=0.03)
    gen = torch.Generator().manual_seed(0)
    B = 4
    pos = (torch.rand(B, 3, generator=gen) - 0.5) * 0.2
    pos[:, 0] = -0.1  # overlapping the goal's side: H_g has a gradient there
    quat = torch.randn(B, 4, generator=gen)
    quat = quat / quat.norm(dim=1, keepdim=True)
    volume = 0.08 * 0.05 * 0.04
    a = 4 / min(g.spacing)
    prob = TrajectoryProblem(g, [Body("box", box, torch.cat([pos, quat], 1), (True,) * 6, (0.01,) * 3 + (0.1,) * 3),
                                 Body("ball", ball, torch.tensor([-0.02, 0.1, 0.0, 0, 0, 0, 1]), (False,) * 6, (1,) * 6)],
                             1, [goal_term("box", goal, (1,), scale=0.02 * volume, sharpness=a),
                                 collision_term("box", "ball", (1,), scale=0.02 * volume, sharpness=a)], B)
    assert prob.dim == 6 and prob.x_scale().tolist() == [0.01] * 3 + [0.1] * 3  # one pose per problem
    res = prob.solve(torch.zeros(B, prob.dim, dtype=torch.float64),
                     SolverConfig(outer_iterations=6, inner_iterations=15, violation_tol=1.0, max_step=2.0))
    assert bool(res.feasible.all())
    q = prob.poses(res.x)["box"][:, 1]
    torch.testing.assert_close(q[:, 3:].norm(dim=1), torch.ones(B), atol=1e-5, rtol=0)
    # judged with sharp functionals (not the ones optimised): less than 3 % of the box outside, no overlap
    sharp = 40 / min(g.spacing)
    outside = ws.goal(box, goal, g, sharpness=sharp, q1=q) / volume
    overlap = ws.collision(box, ball, g, sharpness=sharp, q1=q, q2=torch.tensor([-0.02, 0.1, 0.0, 0, 0, 0, 1.0])) / volume
    assert float(outside.max()) < 0.03 and float(overlap.max()) < 0.01
    # the poses are the base poses composed with the solved offsets (translation added, exp(w) q0)
    torch.testing.assert_close(q, compose_se3(torch.cat([pos, quat], 1), res.x.float()), atol=1e-6, rtol=0)


def test_compose_se3_is_a_rotation_by_the_rotation_vector():
    q0 = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]])
    w = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.5]])
    q = compose_se3(q0, w)
    torch.testing.assert_close(q[0, :3], q0[0, :3])
    torch.testing.assert_close(q[0, 3:], torch.tensor([0.0, 0.0, torch.sin(torch.tensor(0.25)), torch.cos(torch.tensor(0.25))]))
    # composition with a non-trivial base: exp(w) * q0 (world-frame increment)
    w2 = torch.tensor([[0.01, -0.02, 0.0, 0.3, -0.1, 0.2]])
    q1 = compose_se3(q, w2)
    torch.testing.assert_close(q1[0, :3], q0[0, :3] + w2[0, :3])
    from scipy.spatial.transform import Rotation

    expect = (Rotation.from_rotvec(w2[0, 3:].numpy()) * Rotation.from_quat(q[0, 3:].numpy())).as_quat()
    got = q1[0, 3:].numpy()
    assert min(abs(got - expect).max(), abs(got + expect).max()) < 1e-6  # q and -q are one rotation
