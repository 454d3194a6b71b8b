"""The trajectory-problem layer on its own: SE(3) poses with per-problem base poses (the
mug-hanging layout: one pose per restart), analytic terms, the solver's batch; the
Jacobian from one forward and one backward pass ("replicated") against the per-group
backward passes, on an SE(2) pushing-like problem with every term kind."""

from __future__ import annotations

import pytest
import torch

import warp_sdf as ws
from warp_sdf.planning.problem import (
    Body,
    TrajectoryProblem,
    anchor_term,
    collision_term,
    compose_se3,
    contact_term,
    dynamics_term,
    goal_term,
    motion_cost_term,
    step_length_term,
    swept_collision_term,
)
from warp_sdf.planning.solver import SolverConfig, _block_map, _jacobian

from planning_stubs import PushAlongStub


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


def _push_like_problem(device, batch=4, step_count=6, seed=0):
    """An SE(2) problem with every term kind: the split learned term (stub model), H_coll, its swept
    form (2 components), H_PoC, H_g, step lengths, a motion cost and an anchor on per-problem targets
    (it reads ``ctx.index``); the object is held at steps 1-2 (expanded coordinates), the pusher has a
    per-problem base pose. float64 throughout."""
    g = ws.Grid((-0.2, -0.2), (0.2, 0.2), (41, 41))
    gen = torch.Generator().manual_seed(seed)
    obj = ws.sdf_box(g, half_extents=(0.025, 0.02)).double().to(device)
    pusher = ws.sdf_sphere(g, radius=0.015).double().to(device)
    goal = ws.sdf_box(g, half_extents=(0.05, 0.05)).double().to(device)
    pusher0 = torch.tensor([-0.05, 0.01, 0.0], dtype=torch.float64) + 0.01 * torch.randn(batch, 3, generator=gen,
                                                                                         dtype=torch.float64)
    pusher0[:, 2] = 0.0
    bodies = [Body("object", obj, torch.tensor([-0.02, 0.0, 0.3]), (True, True, True), (0.01, 0.01, 0.05), hold=(1, 2)),
              Body("pusher", pusher, pusher0.to(device), (True, True, False), (0.01, 0.01, 0.1))]
    N = step_count
    steps = tuple(range(1, N + 1))
    a = 4 / min(g.spacing)
    target = (torch.randn(batch, N + 1, 3, generator=gen, dtype=torch.float64) * 0.01).to(device)
    stub = PushAlongStub(g)
    terms = [dynamics_term(stub, "object", "pusher", steps, scale=5e-4),
             collision_term("object", "pusher", steps, scale=2e-5, sharpness=a, kind="ineq", bound=1e-5, name="coll"),
             swept_collision_term("object", "pusher", (1, 2, 3), scale=2e-5, sharpness=a, fractions=(0.25, 0.75),
                                  kind="ineq", bound=1e-5, name="coll_swept"),
             contact_term("object", "pusher", steps[2:], scale=0.008, name="poc"),
             goal_term("object", goal, (N,), scale=2e-5, sharpness=a, name="goal"),
             step_length_term("pusher", steps, max_length=0.012, scale=1e-3),
             motion_cost_term("pusher", steps, scale=0.05),
             anchor_term("object", target, (2, N), scale=0.01)]  # step 2 held: 0 once mapped back
    prob = TrajectoryProblem(g, bodies, N, terms, batch)
    off = 0.003 * torch.randn(batch, N, 3, generator=gen, dtype=torch.float64)
    off_p = off.clone()
    off_p[:, :, 0] += torch.linspace(0.0, 0.03, N, dtype=torch.float64)  # the pusher moves towards the object
    x = prob.pack({"object": off.to(device), "pusher": off_p.to(device)})
    return prob, stub, x


def _per_group_jacobian(prob, xe, index):
    """(b, M, E): one backward pass per group (the solver's default path) at expanded coordinates xe."""
    st = prob.structure()
    groups = [(st.group == k).nonzero().squeeze(1) for k in torch.unique(st.group).tolist()]
    leaf = xe.clone().requires_grad_(True)
    ev = prob.evaluate_expanded(leaf, index)
    v = ev.stacked().double()
    return _jacobian(v, ev.blocks, leaf, groups, _block_map(ev, groups, v.shape[1]), st.support), len(groups)


def test_replicated_jacobian_equals_the_per_group_backward_passes(device):
    prob, stub, x = _push_like_problem(device)
    assert prob.dim < prob.dim_expanded  # held steps: the Jacobian lives in expanded coordinates
    index = torch.tensor([3, 0, 2], device=device)  # a subset of the batch, out of order (anchor, base poses)
    xe = prob.expand(x[index])
    ref, group_count = _per_group_jacobian(prob, xe, index)
    samples = stub.samples
    J = prob.jacobian_expanded(xe, index)
    # the network ran on the 3 rows once per step, as in one evaluation (not once per group)
    assert stub.samples - samples == 3 * prob.step_count
    torch.testing.assert_close(J, ref, atol=1e-10, rtol=1e-12)
    # not a trivial agreement: the learned term's and the swept term's rows are filled, and the
    # replicas are one per (chunk, group): here as many as the per-group passes
    replicas = {t.name: n for t, _, _, n, _ in prob._replicas().parts}
    assert prob._replicas().slot_count == group_count and replicas["coll_swept"] == 4 and replicas["dynamics"] == 1
    assert float(J.abs().amax()) > 1.0 and int((J.abs().sum(2) > 0).sum()) > 0.8 * J.shape[0] * J.shape[1]
    # and both are the Jacobian: one backward pass per residual, no structure used
    leaf = xe.clone().requires_grad_(True)
    v = prob.evaluate_expanded(leaf, index).stacked()
    dense = torch.stack([torch.autograd.grad(v[:, r].sum(), leaf, retain_graph=True)[0] if v[:, r].requires_grad
                         else torch.zeros_like(leaf) for r in range(v.shape[1])], 1)
    torch.testing.assert_close(J, dense, atol=1e-10, rtol=1e-12)


def test_replicated_jacobian_in_pieces_and_split_when_out_of_memory(device):
    """Rows in pieces (max_rows) give the same Jacobian; a pass that runs out of memory is split in halves
    and run again (counted), down to one row; one row that does not fit is the caller's error."""
    import dataclasses

    prob, _, x = _push_like_problem(device)
    xe = prob.expand(x)
    ref = prob.jacobian_expanded(xe)
    torch.testing.assert_close(prob.jacobian_expanded(xe, max_rows=3), ref, atol=1e-12, rtol=0)
    i = next(k for k, t in enumerate(prob.terms) if t.learned)
    term, fits = prob.terms[i], {"rows": 1}

    def tight(ctx, steps):  # a card with room for `fits` rows of the network's graph
        if ctx.index.numel() > fits["rows"]:
            raise torch.OutOfMemoryError("CUDA out of memory (test)")
        return term.fn(ctx, steps)

    prob.terms[i] = dataclasses.replace(term, fn=tight)
    J = prob.jacobian_expanded(xe)  # 4 rows -> 2 + 2 -> 1 + 1 + 1 + 1
    torch.testing.assert_close(J, ref, atol=1e-12, rtol=0)
    assert prob.timing["jacobian_splits"] == 3 and prob.jacobian_rows == 1  # later calls start from one row
    torch.testing.assert_close(prob.jacobian_expanded(xe), ref, atol=1e-12, rtol=0)
    assert prob.timing["jacobian_splits"] == 3
    fits["rows"] = 0
    with pytest.raises(torch.OutOfMemoryError):
        prob.jacobian_expanded(xe[:1])
    with pytest.raises(ValueError, match="max_rows"):
        prob.jacobian_expanded(xe, max_rows=0)


def test_jacobian_modes_solve_to_the_same_point(device):
    prob, stub, x = _push_like_problem(device)
    cfg = SolverConfig(outer_iterations=3, inner_iterations=5, violation_tol=1.0, max_step=1.5)
    groups = prob.solve(x, cfg, jacobian="groups")
    samples = stub.samples
    repl = prob.solve(x, cfg, jacobian="replicated")
    torch.testing.assert_close(repl.x, groups.x, atol=1e-10, rtol=0)
    torch.testing.assert_close(repl.violation, groups.violation, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(repl.cost, groups.cost, atol=1e-10, rtol=1e-10)
    assert torch.equal(repl.iterations, groups.iterations) and torch.equal(repl.feasible, groups.feasible)
    assert float((repl.x - x).abs().max()) > 1e-3  # it moved
    # one replicated Jacobian where the per-group path runs one backward pass per group
    group_count = int(torch.unique(prob.structure().group).numel())
    assert groups.backward_passes == group_count * repl.backward_passes
    # network rows: the trial points plus, per Jacobian, the rows it is taken for (accepted ones only)
    assert stub.samples - samples <= 2 * repl.evaluations * prob.step_count
    auto = prob.solve(x, cfg)  # auto: replicated on CUDA, the per-group passes on the CPU
    assert auto.backward_passes == (repl.backward_passes if device == "cuda" else groups.backward_passes)


def test_unknown_jacobian_mode_is_refused():
    prob, _, x = _push_like_problem("cpu", batch=2, step_count=3)
    with pytest.raises(ValueError, match="jacobian must be one of"):
        prob.solve(x, SolverConfig(outer_iterations=1, inner_iterations=1), jacobian="dense")


def test_observed_poses_are_checked_once_where_the_terms_skip_the_check():
    """The terms call the ops without their per-call pose check (a device sync each on a GPU): a problem
    with a non-finite observed pose, or an SE(3) one without a rotation, is refused when it is made."""
    from warp_sdf.planning import problem as pr

    assert pr.VALIDATE_POSES is False
    g = ws.Grid((-0.2, -0.2), (0.2, 0.2), (21, 21))
    box = ws.sdf_box(g, half_extents=(0.02, 0.02)).double()
    with pytest.raises(ValueError, match="pose0 must be finite"):
        TrajectoryProblem(g, [Body("object", box, torch.tensor([0.0, float("nan"), 0.0]))], 2, [], 1)
    g3 = ws.Grid((-0.1,) * 3, (0.1,) * 3, (9, 9, 9))
    ball = ws.sdf_sphere(g3, radius=0.03).double()
    with pytest.raises(ValueError, match="nonzero quaternion"):
        TrajectoryProblem(g3, [Body("mug", ball, torch.zeros(7), (True,) * 6, (0.01,) * 6)], 2, [], 1)
    TrajectoryProblem(g, [Body("object", box, torch.tensor([0.0, 0.01, 0.3]))], 2, [], 1)  # a good one is taken


def test_auto_jacobian_keeps_the_graph_within_the_memory(monkeypatch):
    """auto on the CPU: the per-group passes while the B rows' graph fits in the memory budget; past it the
    replicated Jacobian, in pieces of rows that fit, to the same point."""
    from warp_sdf.planning import problem as pr

    prob, _, x = _push_like_problem("cpu")
    per_row = prob.graph_bytes_per_row(x)
    assert per_row > 0
    cfg = SolverConfig(outer_iterations=2, inner_iterations=4, violation_tol=1.0, max_step=1.5)
    groups = prob.solve(x, cfg, jacobian="groups")
    auto = prob.solve(x, cfg)
    assert prob.timing["jacobian_mode"] == "groups" and auto.backward_passes == groups.backward_passes
    tight, _, _ = _push_like_problem("cpu")
    monkeypatch.setattr(pr, "memory_budget", lambda device: 3 * per_row + 1)
    small = tight.solve(x, cfg)
    assert tight.timing["jacobian_mode"] == "replicated" and tight.jacobian_rows == 3
    torch.testing.assert_close(small.x, groups.x, atol=1e-10, rtol=0)
    assert small.backward_passes < groups.backward_passes


def test_measuring_a_rows_graph_leaves_no_graph_alive():
    """graph_bytes_per_row's measured graph dies with the call: its saved-tensor hook must not hand autograd the
    tensor back (an op that saves its own output then forms a reference cycle through C++ that Python's collector
    cannot break; every solve of the eval's long-lived planner processes leaked one row's graph, 0.6 GB a scene at
    70 x 70, until planners sharing a card ran each other out of memory)."""
    import gc

    prob, _, x = _push_like_problem("cpu")

    def live():
        gc.collect()
        return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor) and o.grad_fn is not None)

    prob.graph_bytes_per_row(x)  # caches warmed
    before = live()
    sizes = [prob.graph_bytes_per_row(x) for _ in range(3)]
    assert live() == before and len(set(sizes)) == 1 and sizes[0] > 0


def test_memory_budget_cap_from_the_environment(monkeypatch):
    """$WARP_SDF_GRAPH_MEMORY_GB caps the graph budget (planners sharing one card); a bad value is a clear error."""
    from warp_sdf.planning import problem as pr

    monkeypatch.delenv(pr.GRAPH_MEMORY_ENV, raising=False)
    free = pr.memory_budget("cpu")
    assert free > 0
    monkeypatch.setenv(pr.GRAPH_MEMORY_ENV, "0.25")
    assert pr.memory_budget("cpu") == min(2**28, free)
    monkeypatch.setenv(pr.GRAPH_MEMORY_ENV, "1e6")
    assert abs(pr.memory_budget("cpu") - free) < 2**30  # a cap above what is free leaves the free budget
    for bad in ("lots", "0", "-1", "inf"):
        monkeypatch.setenv(pr.GRAPH_MEMORY_ENV, bad)
        with pytest.raises(ValueError, match="WARP_SDF_GRAPH_MEMORY_GB"):
            pr.memory_budget("cpu")

