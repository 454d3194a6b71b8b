"""The pushing planner (problem (2) of the paper) against a stub dynamics model (tests only).

The stub (:mod:`planning_stubs`) is an analytic quasi-static pushing model computed from
the SDFs; it stands in for the learned model, which these tests do not need. Scenes are
small (a 41 x 41 grid over 0.4 m, 1 cm spacing) so that a plan takes seconds.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf.errors import UsageError
from warp_sdf.planning import problem as P
from warp_sdf.planning.push import PushConfig, build_push_problem, solve_push_node
from warp_sdf.planning.scenes import (
    PushScene,
    fits_at_some_yaw,
    load_push_scene,
    push_scene_from_dict,
    sample_push_scene,
    sample_push_scenes,
    save_push_scene,
)
from warp_sdf.planning.search import plan_push, search_phases
from warp_sdf.planning.solver import _block_map, _jacobian

from planning_stubs import PushAlongStub


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # small tensors: one thread is faster, and the machine is shared
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _config(**kw):
    # pinned (not the defaults, which follow the data): pushes of at most 12 mm per step
    base = dict(grid_lo=(-0.2, -0.2), grid_hi=(0.2, 0.2), grid_shape=(41, 41), free_steps=3, push_steps=8,
                push_step_max=0.012, free_step_max=0.04, dynamics_tol=5e-4)
    base.update(kw)
    return PushConfig(**base)


def _scene(goal_x=0.1, theta=0.3, pusher=(-0.07, 0.03)):
    from warp_sdf.sim import shapes

    return PushScene(shape=shapes.box_shape(0.05, 0.04), pusher_radius=0.015, object_pose0=[-0.02, 0.0, theta],
                     pusher_xy0=list(pusher), goal=shapes.goal_region(center=(goal_x, 0.0), half_extent=0.05),
                     table_half_extent=0.2).validate()


def _executed_coverage(stub, grid, scene, pusher_xy):
    """Goal coverage after the stub executes the pusher path open loop, independently of the
    planner: the stub resamples its own predictions step after step (it never rotates the
    object), the object's displacement is that of the soft centroid of its inside, and the
    coverage is exact (polygon clipping) at the start pose moved by it."""
    from warp_sdf.sim import check

    a = 4.0 / min(grid.spacing)
    pts = grid.points()

    def centroid(phi):
        w = torch.sigmoid(-a * phi)
        return (w[..., None] * pts).sum((0, 1)) / w.sum()

    start = _rollout(stub, grid, scene, pusher_xy[:0])
    end = _rollout(stub, grid, scene, pusher_xy)
    pose = np.asarray(scene.object_pose0, dtype=np.float64).copy()
    pose[:2] += (centroid(end) - centroid(start)).double().numpy()
    return check.goal_coverage(scene.shape.footprint, pose, scene.goal.polygon)


def _rollout(stub, grid, scene, pusher_xy):
    """The stub executed open loop from the scene with the planned pusher path: the final object SDF."""
    phi_obj = scene.shape.sdf(grid)
    disc = ws.sdf_sphere(grid, radius=scene.pusher_radius)
    path = np.concatenate([scene.pusher_xy0[None], pusher_xy], 0)
    q = torch.zeros(len(path), 3)
    q[:, :2] = torch.as_tensor(path, dtype=torch.float32)
    pushers = ws.transform(disc, grid, q)
    phi = ws.transform(phi_obj, grid, torch.tensor(scene.object_pose0, dtype=torch.float32)[None])
    with torch.no_grad():
        for t in range(1, len(path)):
            phi = stub(phi, pushers[t - 1:t], pushers[t:t + 1])
    return phi[0]


# ---------------------------------------------------------------------------- scenes


def test_scene_generator_is_seeded_and_valid():
    a = sample_push_scenes(6, seed=11)
    b = sample_push_scenes(6, seed=11)
    assert [s.to_dict() for s in a] == [s.to_dict() for s in b]
    assert sample_push_scene(11, 3).to_dict() == a[3].to_dict()  # any scene alone
    assert sample_push_scene(12, 3).to_dict() != a[3].to_dict()
    for s in a:
        s.validate()
        assert s.start_coverage() <= 0.05
        assert fits_at_some_yaw(np.asarray(s.shape.footprint), s.goal.half_extent)
        assert np.abs(s.goal.polygon).max() <= s.table_half_extent + 1e-12
    kinds = {sample_push_scene(5, i, kind="l_shape").shape.kind for i in range(3)}
    assert kinds == {"l_shape"}


def test_scene_file_round_trip(tmp_path):
    s = sample_push_scene(3, 0, kind="box")
    path = tmp_path / "scene.json"
    save_push_scene(s, path)
    t = load_push_scene(path)
    assert t.to_dict() == s.to_dict()
    np.testing.assert_allclose(t.shape.footprint, s.shape.footprint)


@pytest.mark.parametrize("case, message", [
    ("malformed", "not valid JSON"),
    ("off_table", "off the table"),
    ("small_goal", "smaller than the object"),
    ("pusher_inside", "pusher starts inside the object"),
    ("missing", "missing 'pusher_radius'"),
])
def test_bad_scenes_raise_usage_errors_naming_the_file(tmp_path, case, message):
    good = sample_push_scene(3, 1, kind="box").to_dict()
    path = tmp_path / f"{case}.json"
    if case == "malformed":
        path.write_text('{"shape": {"kind": "box",')
    else:
        bad = json.loads(json.dumps(good))
        if case == "off_table":
            bad["object_pose0"] = [0.29, 0.0, 0.0]
        elif case == "small_goal":
            bad["goal"]["half_extent"] = 0.02
        elif case == "pusher_inside":
            bad["pusher_xy0"] = bad["object_pose0"][:2]
        elif case == "missing":
            del bad["pusher_radius"]
        path.write_text(json.dumps(bad))
    with pytest.raises(UsageError, match=message) as info:
        load_push_scene(path)
    assert str(path) in str(info.value)


# ---------------------------------------------------------------------------- the problem


def test_h_dynamics_is_the_mean_squared_difference():
    g = torch.Generator().manual_seed(0)
    a, b, c, d = (torch.randn(3, 9, 7, generator=g) for _ in range(4))

    def model(phi1_prev, phi2_prev, phi2):
        return 0.5 * phi1_prev + phi2 - phi2_prev

    expect = ((0.5 * a + c - b - d) ** 2).mean(dim=(1, 2))
    torch.testing.assert_close(P.h_dynamics(model, a, b, c, d), expect)
    with pytest.raises(ValueError, match="shape"):
        P.h_dynamics(lambda *x: x[0][:, :3], a, b, c, d)


def test_structured_jacobian_of_the_push_problem_matches_autograd():
    """Grouped backward passes (in expanded coordinates, object held in free phases) give the
    same Jacobian as one backward pass per residual, and mapping it back gives d/dx."""
    cfg = _config(push_steps=4)
    scene = _scene()
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(scene, stub, 2, cfg)
    prob = spec.problem
    assert prob.dim < prob.dim_expanded  # the held object steps are not variables
    st = prob.structure()
    groups = [(st.group == k).nonzero().squeeze(1) for k in torch.unique(st.group).tolist()]
    assert len(groups) <= 20  # a constant number of passes, however long the trajectory
    x = spec.x0[[2, 9]] + 1e-3 * torch.randn(2, prob.dim, dtype=torch.float64,
                                              generator=torch.Generator().manual_seed(1))

    def evaluated():
        xe = prob.expand(x).clone().requires_grad_(True)
        ev = prob.evaluate_expanded(xe)
        return xe, ev, ev.stacked().double()

    xe, ev, v = evaluated()
    J = _jacobian(v, ev.blocks, xe, groups, _block_map(ev, groups, v.shape[1]), st.support)
    xr = x.clone().requires_grad_(True)
    vr = prob.evaluate(xr).stacked().double()
    full = torch.stack([torch.autograd.grad(vr[:, r].sum(), xr, retain_graph=True, allow_unused=True)[0]
                        if vr[:, r].requires_grad else torch.zeros_like(xr) for r in range(vr.shape[1])], 1)
    torch.testing.assert_close(J @ prob.expansion(), full, atol=1e-6, rtol=1e-5)


def test_replicated_jacobian_of_the_push_problem_equals_the_grouped_one():
    """The push problem (two pushes: held object steps, swept collision, the split learned term) in
    float32 as planned: one forward and one backward pass give the grouped passes' Jacobian."""
    cfg = _config(push_steps=4)
    spec = build_push_problem(_scene(), PushAlongStub(cfg.grid()), 2, cfg)
    prob = spec.problem
    st = prob.structure()
    groups = [(st.group == k).nonzero().squeeze(1) for k in torch.unique(st.group).tolist()]
    index = torch.tensor([9, 2, 14])
    gen = torch.Generator().manual_seed(3)
    x = spec.x0[index] + 1e-3 * torch.randn(3, prob.dim, dtype=torch.float64, generator=gen)
    xe = prob.expand(x).clone().requires_grad_(True)
    ev = prob.evaluate_expanded(xe, index)
    v = ev.stacked().double()
    ref = _jacobian(v, ev.blocks, xe, groups, _block_map(ev, groups, v.shape[1]), st.support)
    J = prob.jacobian_expanded(xe.detach(), index)
    # the same float32 operations on the same rows: equal up to the order of float64 sums
    torch.testing.assert_close(J, ref, atol=1e-9, rtol=1e-9)
    assert float(ref.abs().max()) > 100.0


def test_jacobian_mode_reaches_every_stage_and_the_command_line(monkeypatch):
    """``--jacobian`` sets PushConfig.jacobian (default auto), every solve of a node uses it, and an
    unknown mode is refused."""
    import argparse

    from warp_sdf.planning.commands import add_arguments, config_from_args
    from warp_sdf.planning.solver import SolverConfig

    parser = argparse.ArgumentParser()
    add_arguments(parser, "push")
    stub = PushAlongStub(_config().grid())
    assert config_from_args(parser.parse_args(["--seed", "3"]), stub).jacobian == "auto"
    forced = parser.parse_args(["--seed", "3", "--jacobian", "replicated"])
    assert config_from_args(forced, stub).jacobian == "replicated"
    with pytest.raises(SystemExit):
        parser.parse_args(["--seed", "3", "--jacobian", "dense"])
    with pytest.raises(ValueError, match="jacobian"):
        _config(jacobian="dense")
    seen = []
    solve = P.TrajectoryProblem.solve

    def recorded(self, x0, config=None, progress=None, jacobian="auto", cuda_graph=False):
        seen.append((jacobian, cuda_graph))
        return solve(self, x0, config, progress, jacobian, cuda_graph)  # the graph: ignored on the CPU

    monkeypatch.setattr(P.TrajectoryProblem, "solve", recorded)
    quick = SolverConfig(outer_iterations=1, inner_iterations=2, violation_tol=1.0)
    cfg = _config(push_steps=3, jacobian="replicated", place_solver=quick, solver=quick, prefix_solver=quick,
                  refine_solver=quick, solver_graph=True)
    solve_push_node(_scene(goal_x=0.12), stub, 1, cfg)  # infeasible: place, main, then the prefix check's two
    assert len(seen) >= 3 and set(seen) == {("replicated", True)}
    # --cuda-graph: which steps are graphed (bare: all)
    for flags, parts in (([], (False, False)), (["--cuda-graph"], (True, True)), (["--cuda-graph", "solver"], (False, True)),
                         (["--cuda-graph", "shoot"], (True, False))):
        c = config_from_args(parser.parse_args(["--seed", "3", *flags]), stub)
        assert (c.cuda_graph, c.solver_graph) == parts, flags


def test_held_object_keeps_its_pose_in_free_phases():
    cfg = _config(push_steps=4)
    spec = build_push_problem(_scene(), PushAlongStub(cfg.grid()), 2, cfg)
    x = torch.randn(3, spec.problem.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.01
    poses = spec.problem.poses(x)["object"]
    phases = spec.phase_of_step
    for t in range(1, len(phases)):
        if spec.phases[phases[t]] == "free":
            torch.testing.assert_close(poses[:, t], poses[:, t - 1], atol=0, rtol=0)
        else:
            assert not torch.equal(poses[:, t], poses[:, t - 1])
    torch.testing.assert_close(poses[:, 0], torch.tensor(_scene().object_pose0, dtype=torch.float32).expand(3, 3))


# ---------------------------------------------------------------------------- planning


def test_plan_moves_the_object_into_the_goal_under_the_stub(tmp_path):
    cfg = _config()
    scene = _scene(goal_x=0.08)
    stub = PushAlongStub(cfg.grid())
    seen = []
    plan = plan_push(scene, stub, cfg, progress=lambda info: seen.append(info["best_violation"]))
    assert plan.verdict == "solved"
    assert plan.phases == ("free", "push")
    assert plan.violation <= 1.0
    assert all(v <= 1.0 for v in plan.constraints.values())
    assert len(plan.pusher_xy) == cfg.free_steps + cfg.push_steps and seen
    # the predicted final pose puts the footprint (almost) inside the goal, exactly by polygon clipping
    from warp_sdf.sim import check

    assert check.goal_coverage(scene.shape.footprint, plan.predicted_final_pose, scene.goal.polygon) >= 0.97
    # the model's own open-loop execution (registered poses) agrees, and so does an independent
    # execution of the stub
    assert plan.rollout_coverage >= 0.95
    np.testing.assert_allclose(plan.rollout_final_pose[:2], plan.predicted_final_pose[:2], atol=0.012)
    assert _executed_coverage(stub, cfg.grid(), scene, plan.pusher_xy) >= 0.95
    # the pusher starts where the scene has it and keeps to its step limits
    path = np.concatenate([scene.pusher_xy0[None], plan.pusher_xy], 0)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps[:cfg.free_steps].max() <= cfg.free_step_max + cfg.step_tol
    assert steps[cfg.free_steps:].max() <= cfg.push_step_max + cfg.step_tol
    # the plan file is what `warp-sdf check push` reads
    f = tmp_path / "plan.json"
    f.write_text(json.dumps(plan.to_plan_file(scene)))
    loaded = check.load_plan(f)
    np.testing.assert_allclose(np.asarray(loaded["pusher_xy"]), plan.pusher_xy)
    assert loaded["planner"]["verdict"] == "solved"


def test_dynamics_on_its_own_coarser_grid():
    """A model that declares a coarser grid gets its inputs rendered there (the planner's
    lever on the network's cost), and the plan still works."""
    cfg = _config()
    coarse = ws.Grid(cfg.grid_lo, cfg.grid_hi, (31, 31))
    stub = PushAlongStub(coarse)
    shapes = []
    inner = stub.__call__

    class Recording:
        grid = coarse

        def __call__(self, a, b, c):
            shapes.append(tuple(a.shape[1:]))
            return inner(a, b, c)

    plan = plan_push(_scene(goal_x=0.08), Recording(), cfg)
    assert set(shapes) == {(31, 31)}
    assert plan.verdict == "solved" and plan.rollout_coverage >= 0.95


def test_batched_restarts_equal_solving_them_one_by_one():
    cfg = _config(push_steps=6)
    scene = _scene(goal_x=0.06)
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(scene, stub, 1, cfg)
    from warp_sdf.planning.solver import SolverConfig

    sc = SolverConfig(outer_iterations=2, inner_iterations=6, violation_tol=1.0)
    batch = spec.problem.solve(spec.x0, sc)
    for b in range(spec.x0.shape[0]):
        one = spec.problem.solve(spec.x0[b:b + 1], sc)
        assert int(one.iterations[0]) == int(batch.iterations[b])
        torch.testing.assert_close(one.x[0], batch.x[b], atol=2e-4, rtol=0)


def test_unreachable_goal_is_infeasible_not_an_error():
    """One push of 3 steps cannot carry the object 10 cm: the verdict is infeasible, with its violation."""
    cfg = _config(push_steps=3, max_push_phases=1)
    plan = plan_push(_scene(goal_x=0.12), PushAlongStub(cfg.grid()), cfg)
    assert plan.verdict == "infeasible"
    assert math.isfinite(plan.violation) and plan.violation > 1.0
    assert plan.pusher_xy.shape == (cfg.free_steps + cfg.push_steps, 2) and np.all(np.isfinite(plan.pusher_xy))
    assert plan.summary()["verdict"] == "infeasible"
    # the least violating plan is executed in the model too (where the model itself moves the object): only it
    assert math.isfinite(plan.rollout_coverage) and np.all(np.isfinite(plan.rollout_final_pose))
    assert [np.isfinite(np.array(n["rollout_coverage"], dtype=float)).sum() for n in plan.nodes] == [1]
    # every restart is kept for a later study of the choice (eval push-plan rows), the chosen one among them
    from warp_sdf.planning.evaluate import candidates

    cands = json.loads(json.dumps(candidates(plan)))
    assert [c["pushes"] for c in cands] == [1]
    xy = np.array(cands[0]["pusher_xy"])
    assert xy.shape == (len(cands[0]["violation"]),) + plan.pusher_xy.shape
    assert np.abs(xy - plan.pusher_xy).max(axis=(1, 2)).min() <= 1e-5
    assert len(cands[0]["rollout_final_pose"]) == len(cands[0]["violation"])


def test_rollout_selection_picks_the_best_execution_of_an_infeasible_search():
    """With no feasible restart, select="rollout" takes the restart whose open-loop execution in the model
    covers the goal best (among those whose other constraints are near tolerance), select="violation" the
    least violating one; a feasible restart wins either way."""
    from types import SimpleNamespace as N

    from warp_sdf.planning.search import _pick

    def node(viol, cov, other, feasible=False):
        v = np.array(viol)
        return N(feasible=feasible, best=int(np.argmin(v)), violation=v, cost=np.zeros(len(v)),
                 rollout_coverage=np.array(cov), violation_other=np.array(other))

    a = node([1.2, 1.5, 1.1], [0.2, 0.9, np.nan], [0.5, 0.5, 0.5])
    b = node([1.3, 2.0], [0.95, 0.99], [0.8, 9.0])  # restart 1: best coverage, but its pusher breaks a constraint
    assert _pick([a, b], "violation") == (a, 2)
    assert _pick([a, b], "rollout", slack=2.0) == (b, 0)
    assert _pick([a, b], "rollout", slack=10.0) == (b, 1)
    c = node([0.9], [0.0], [0.1], feasible=True)
    assert _pick([a, b, c], "rollout") == (c, 0)
    # prefer_fewer: the first node (fewest pushes) whose best candidate reaches it; over all nodes otherwise
    assert _pick([a, b], "rollout", slack=2.0, prefer_fewer=0.85) == (a, 1)
    assert _pick([a, b], "rollout", slack=2.0, prefer_fewer=0.95) == (b, 0)
    assert _pick([a, b], "rollout", slack=2.0, prefer_fewer=0.999) == (b, 0)
    assert _pick([a, b, c], "rollout", prefer_fewer=0.85) == (c, 0)  # a feasible restart still wins
    # the order: coverage in integer bins of COVERAGE_TIE, then violation; NaN last
    from warp_sdf.planning.search import COVERAGE_TIE, rollout_key

    assert rollout_key(1 - 2e-16, 5.0) == rollout_key(1 - 6e-16, 5.0) == (-round(1 / COVERAGE_TIE), 5.0)
    assert rollout_key(0.9, 1.0) < rollout_key(0.9, 2.0) < rollout_key(0.8, 0.0) < rollout_key(float("nan"), 0.0)
    assert rollout_key(0.9, float("nan")) > rollout_key(0.9, 1e30)
    # prefer_fewer compares the real coverage: exactly at the threshold is enough
    at = node([3.0], [0.9], [0.5])
    assert _pick([at, node([1.0], [1.0], [0.5])], "rollout", prefer_fewer=0.9) == (at, 0)
    # two executions fully in the goal differ only by rounding: the less violating one is taken
    one = node([12.9], [1 - 6e-16], [0.5])
    two = node([120.0, 130.0], [1 - 2e-16, 0.97], [0.5, 0.5])
    assert _pick([one, two], "rollout") == (one, 0)
    assert _pick([node([12.9], [0.9999], [0.5]), two], "rollout")[0] is two  # a real difference still counts
    with pytest.raises(ValueError, match="select"):
        _config(select="best")


def test_rollout_selection_on_an_unreachable_goal():
    """The same infeasible scene as above, planned with select="rollout": still an infeasible verdict, and the
    plan is the restart whose model execution covers the goal best (every restart was executed)."""
    cfg = _config(push_steps=3, max_push_phases=1, select="rollout")
    plan = plan_push(_scene(goal_x=0.12), PushAlongStub(cfg.grid()), cfg)
    assert plan.verdict == "infeasible" and math.isfinite(plan.rollout_coverage)
    covs = [c for n in plan.nodes for c in n["rollout_coverage"]]
    assert all(c is not None for c in covs) and plan.rollout_coverage == pytest.approx(max(covs))


class _StillStub:
    """Test stub: a model under which the object never moves."""

    def __init__(self, grid):
        self.grid = grid
        self.samples = 0

    def __call__(self, phi1_prev, phi2_prev, phi2):
        self.samples += len(phi1_prev)
        return phi1_prev


def test_a_judge_must_also_reach_the_goal():
    """--judge: the rollout choice ranks the lower of the model's and the judge's coverage. The model as its
    own judge changes nothing; a judge under which the object stays put covers nothing, so no restart passes
    the rollout check and the plan is reported infeasible, with the judge's coverage recorded."""
    from types import SimpleNamespace as N

    from warp_sdf.planning.push import choice_coverage
    from warp_sdf.planning.search import _pick

    np.testing.assert_array_equal(choice_coverage([0.9, np.nan, 1.0], [0.2, 0.5, None]), [0.2, np.nan, 0.0])
    a = N(feasible=False, best=0, violation=np.array([1.2, 1.5]), cost=np.zeros(2),
          rollout_coverage=np.array([1.0, 0.9]), violation_other=np.array([0.5, 0.5]), judge_coverage=np.array([0.3, 0.8]))
    assert _pick([a], "rollout") == (a, 1)
    a.judge_coverage = None
    assert _pick([a], "rollout") == (a, 0)

    cfg = _config(push_steps=4, max_push_phases=1, select="rollout")
    scene = _scene(goal_x=0.05)
    alone = plan_push(scene, PushAlongStub(cfg.grid()), cfg)
    same = plan_push(scene, PushAlongStub(cfg.grid()), cfg, judge=PushAlongStub(cfg.grid()))
    np.testing.assert_array_equal(alone.pusher_xy, same.pusher_xy)
    assert same.verdict == alone.verdict and same.judge_coverage == pytest.approx(same.rollout_coverage, abs=1e-9)
    assert math.isnan(alone.judge_coverage) and "judge_coverage" not in alone.summary()
    assert alone.rollout_coverage > 0.3  # the model does move the object into the goal
    still = plan_push(scene, PushAlongStub(cfg.grid()), cfg, judge=_StillStub(cfg.grid()))
    start = scene.coverage(np.asarray(scene.object_pose0))
    assert still.verdict == "infeasible" and still.judge_coverage == pytest.approx(start, abs=1e-6)
    assert all(c == pytest.approx(start, abs=1e-6) for n in still.nodes for c in n["judge_coverage"] if c is not None)
    with pytest.raises(ValueError, match="rollout check"):
        plan_push(scene, PushAlongStub(cfg.grid()), _config(max_push_phases=1, rollout_check=False),
                  judge=_StillStub(cfg.grid()))


def test_shooting_improves_what_the_model_executes():
    """shoot_push from a push that stops short of the goal: after it, the stub's own open-loop execution of
    the path (computed independently, _executed_coverage) covers more of the goal, within the step limits."""
    from warp_sdf.planning.push import shoot_push

    cfg = _config(max_push_phases=1)
    scene = _scene(goal_x=0.08)
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(scene, stub, 1, cfg)
    N = spec.problem.step_count
    # behind the object (its centre at x = -0.02), moving +x at 4 mm per step through the push phase
    path = np.zeros((1, N + 1, 3))
    path[0, 0, :2] = scene.pusher_xy0
    start = np.array([-0.02 - 0.025 - 0.015 + 0.001, 0.0])
    for t in range(1, N + 1):
        k = max(0, t - cfg.free_steps)
        path[0, t, :2] = start + [0.004 * k, 0.0] if t >= cfg.free_steps else (
            scene.pusher_xy0 + (start - scene.pusher_xy0) * t / cfg.free_steps)
    before = _executed_coverage(stub, cfg.grid(), scene, path[0, 1:, :2])
    out = shoot_push(spec.problem, stub, scene, torch.as_tensor(path, dtype=torch.float32), spec.phase_of_step,
                     spec.phases, cfg, iterations=25, lr=2e-3).numpy()
    after = _executed_coverage(stub, cfg.grid(), scene, out[0, 1:, :2])
    assert after > before + 0.1, (before, after)
    np.testing.assert_allclose(out[0, 0], path[0, 0])  # the observed start stays
    steps = np.linalg.norm(np.diff(out[0, cfg.free_steps:, :2], axis=0), axis=1)
    assert steps.max() <= cfg.push_step_max + 2 * cfg.step_tol


def test_a_shot_plan_reports_its_own_constraints():
    """solve_push_node with shooting: a shot restart's pusher path is the plan, its object path the model's
    execution of it, and its violation is problem (2)'s terms at that plan (recomputed independently here)."""
    cfg = _config(push_steps=4, max_push_phases=1, select="rollout", shoot_iterations=60, shoot_keep=4,
                  select_slack=100.0)
    scene = _scene(goal_x=0.08)  # one restart's execution ends half in the goal; shooting takes it further
    stub = PushAlongStub(cfg.grid())
    node = solve_push_node(scene, stub, 1, cfg)
    assert node.shot is not None and node.shot.any()
    spec = build_push_problem(scene, stub, 1, cfg)
    b = int(np.nonzero(node.shot)[0][0])
    p0o, p0p = np.asarray(scene.object_pose0), np.array([*scene.pusher_xy0, 0.0])
    pus = np.concatenate([node.pusher_xy[b:b + 1], np.zeros((1, node.pusher_xy.shape[1], 1))], -1)
    x = spec.problem.pack({"object": torch.as_tensor(node.object_pose[b:b + 1, 1:] - p0o).expand(
        spec.problem.batch, -1, -1), "pusher": torch.as_tensor(pus[:, 1:] - p0p).expand(spec.problem.batch, -1, -1)})
    with torch.no_grad():
        vals = spec.problem.values(x.to(spec.x0.dtype))
    worst = 0.0
    for term in spec.problem.terms:
        if term.kind == "cost":
            continue
        v = vals[term.name][0].double() / term.scale
        v = v.abs() if term.kind == "eq" else v.clamp_min(0)
        worst = max(worst, float(v.max()))
    assert node.violation[b] == pytest.approx(worst, rel=1e-4, abs=1e-6)
    np.testing.assert_allclose(node.object_pose[b, -1], node.rollout_pose[b, -1], atol=1e-5)


def test_shooting_keeps_a_solution_whose_shot_plan_violates(monkeypatch):
    """A restart that is a solution already (feasible, the model's execution in the goal) is not traded for a shot
    path whose plan breaks problem (2)'s terms, however much the model's coverage rises: it keeps its seed exactly
    (path, the model's execution, its filter); under the rule before (``shoot_keeps_solutions=False``) the same
    restart loses its solution. The shooting here is patched to end the pusher inside the object and the
    execution of the shot paths to report full coverage: the rule, not the shooting, is under test."""
    import dataclasses

    from warp_sdf.planning import push as PP
    from warp_sdf.planning.evaluate import candidates

    cfg = _config(max_push_phases=1, select="rollout", shoot_iterations=2, shoot_keep=4)
    scene = _scene(goal_x=0.08)  # restart 2 is feasible and its execution ends wholly in the goal
    stub = PushAlongStub(cfg.grid())
    real_exec = PP.execute_in_model
    state = {"shot": False, "seeds": None, "first": None}

    def execute(problem, dynamics, scene, pusher_poses):
        qo, cov = real_exec(problem, dynamics, scene, pusher_poses)
        if state["shot"]:  # the shot paths
            return qo, np.ones_like(cov)
        if state["first"] is None:
            state["first"] = qo
        return qo, np.minimum(cov, 0.97)  # the seeds: solutions, but short of full coverage

    def shoot(problem, dynamics, scene, pusher_poses, *args, **kwargs):
        state["shot"], state["seeds"] = True, pusher_poses.detach().clone()
        out = pusher_poses.clone()
        out[:, -1, :2] = torch.as_tensor(scene.object_pose0[:2], dtype=out.dtype)
        return out

    monkeypatch.setattr(PP, "execute_in_model", execute)
    monkeypatch.setattr(PP, "shoot_push", shoot)
    node = solve_push_node(scene, stub, 1, cfg)
    tol = cfg.solver.violation_tol
    assert state["shot"] and node.feasible and node.timing["shot_kept_seed"] >= 1
    assert node.violation[2] <= tol and not node.shot[2] and node.violation_other[2] <= cfg.select_slack
    assert node.rollout_coverage[2] == pytest.approx(0.97)
    np.testing.assert_allclose(node.rollout_pose[2], state["first"][2])  # the seed's own execution
    seeds = state["seeds"].double().numpy()
    assert np.abs(seeds[:, :, :2] - node.pusher_xy[2][None]).max(axis=(1, 2)).min() <= 1e-5  # the seed's path
    state.update(shot=False, first=None)
    cands = json.loads(json.dumps(candidates(plan_push(scene, stub, cfg))))  # the rows of eval push-plan say so
    assert cands[0]["shot_kept_seed"] == node.timing["shot_kept_seed"]
    assert not cands[0].get("shot", [False] * len(node.violation))[2]
    state.update(shot=False, first=None)
    judged = solve_push_node(scene, stub, 1, cfg, judge=PushAlongStub(cfg.grid()))  # the check reads a judge too
    assert judged.feasible and not judged.shot[2] and judged.timing["shot_kept_seed"] >= 1
    state.update(shot=False, first=None)
    old = solve_push_node(scene, stub, 1, dataclasses.replace(cfg, shoot_keeps_solutions=False))
    assert old.shot[2] and old.violation[2] > 10 * tol and old.timing["shot_kept_seed"] == 0


def test_shot_lost_solution_reads_the_checked_coverages():
    """The rule on its own: a solution is lost where the shot plan's terms or its checked coverage (with a judge,
    the lower of the two models') fall short; a seed that was no solution is never "lost"; rows not shot never."""
    from warp_sdf.planning.evaluate import scene_config
    from warp_sdf.planning.push import shot_lost_solution

    shot = np.array([True, True, True, True, False])
    seed_v, seed_c = np.array([0.5, 0.5, 1.5, 0.5, 0.5]), np.array([0.97, 0.97, 0.97, 0.9, 0.97])
    shot_v, shot_c = np.array([3.0, 0.5, 3.0, 3.0, 3.0]), np.array([1.0, 0.4, 1.0, 1.0, 1.0])  # row 1: a judge's 0.4
    np.testing.assert_array_equal(shot_lost_solution(shot, seed_v, seed_c, shot_v, shot_c, 1.0, 0.95),
                                  [True, True, False, False, False])
    st = {"use_collision": True, "use_contact": True, "max_pushes": 2, "select": "rollout"}
    stub = PushAlongStub(_config().grid())
    assert scene_config({**st, "shoot": 30, "shoot_keeps_solutions": True}, stub).shoot_keeps_solutions
    assert not scene_config({**st, "shoot": 30}, stub).shoot_keeps_solutions  # a row of the rule before
    assert scene_config(st, stub).shoot_keeps_solutions


def test_search_expands_only_feasible_prefixes():
    from types import SimpleNamespace as N

    calls = []

    def solve(feasible, prefix):
        def f(pushes):
            calls.append(pushes)
            return N(feasible=feasible[pushes - 1], prefix_feasible=prefix[pushes - 1])
        return f

    assert len(search_phases(solve([True, True], [True, True]), 2)) == 1 and calls == [1]
    calls.clear()
    assert len(search_phases(solve([False, True], [True, True]), 2)) == 2 and calls == [1, 2]
    calls.clear()
    assert len(search_phases(solve([False, True], [False, True]), 2)) == 1 and calls == [1]
    calls.clear()
    assert len(search_phases(solve([False, False], [True, True]), 1)) == 1 and calls == [1]


@pytest.mark.slow
def test_two_push_phases_when_one_cannot_reach():
    """Pushes of 6 steps (7.2 cm at most): one is too short for this goal, two reach it."""
    cfg = _config(push_steps=6)
    scene = _scene(goal_x=0.1)
    stub = PushAlongStub(cfg.grid())
    plan = plan_push(scene, stub, cfg)
    assert [n["phases"] for n in plan.nodes] == [["free", "push"], ["free", "push", "free", "push"]]
    assert not plan.nodes[0]["feasible"] and plan.nodes[0]["prefix_feasible"]
    assert plan.verdict == "solved" and plan.phases == ("free", "push", "free", "push")
    assert plan.rollout_coverage >= 0.95
    assert _executed_coverage(stub, cfg.grid(), scene, plan.pusher_xy) >= 0.95


# ---------------------------------------------------------------------------- obstacles (paper 7.2.5)


def test_obstacle_scenes_round_trip_and_bad_obstacles_are_refused(tmp_path):
    from warp_sdf.planning.evaluate import eval_scene
    from warp_sdf.planning.scenes import Obstacle, place_obstacle

    s = eval_scene({"seed": 3, "shape": "box", "obstacle": True}, 0)
    assert len(s.obstacles) == 1 and eval_scene({"seed": 3, "shape": "box"}, 0).obstacles == ()
    assert s.to_dict() == eval_scene({"seed": 3, "shape": "box", "obstacle": True}, 0).to_dict()  # seeded
    ob = s.obstacles[0]
    assert ob.distance(s.pusher_xy0) > s.pusher_radius  # placed clear of the pusher, object and goal
    path = tmp_path / "scene.json"
    save_push_scene(s, path)
    t = load_push_scene(path)
    assert t.to_dict() == s.to_dict()
    np.testing.assert_allclose(t.obstacles[0].polygon(), ob.polygon())
    # the box's outline: corners at distance 0, its centre inside by the smaller half side
    assert abs(ob.distance(ob.polygon()[0])) < 1e-12
    assert ob.distance(ob.center) == pytest.approx(-ob.half_extents.min())
    good = s.to_dict()
    for change, message in [
        ({"center": good["object_pose0"][:2], "half_extents": [0.01, 0.01]}, "overlaps the object"),
        ({"center": good["goal"]["center"], "half_extents": [0.01, 0.01]}, "overlaps the goal"),
        ({"center": good["pusher_xy0"], "half_extents": [0.005, 0.005]}, "overlaps the pusher"),
        ({"center": [0.29, 0.29], "half_extents": [0.03, 0.03]}, "off the table"),
        ({"center": [0.2, 0.2], "half_extents": [0.0, 0.03]}, "half_extents must be positive"),
        ({"center": [0.2, 0.2]}, "missing 'half_extents'"),
    ]:
        bad = dict(good, obstacles=[change])
        with pytest.raises(UsageError, match=message):
            push_scene_from_dict(bad)
    with pytest.raises(UsageError, match="'obstacles' must be a list"):
        push_scene_from_dict(dict(good, obstacles={"center": [0, 0]}))
    with pytest.raises(ValueError, match="half_extents"):
        Obstacle([0, 0], [-1, 1])
    assert place_obstacle(s, 3).obstacles[1:] != ()  # a second one beside the first


def test_plan_keeps_the_pusher_out_of_an_obstacle_in_its_way(tmp_path):
    """The stub's plan pushes from the left; a box put where that pusher path runs is avoided by the
    replanned path (within H_coll's tolerance: about 1 mm), the plan still solves the scene, and
    Newton's execution reports the same clearance."""
    import dataclasses

    from warp_sdf.planning.pipeline import plan_and_check
    from warp_sdf.planning.scenes import Obstacle
    from warp_sdf.sim.check import obstacle_clearances

    cfg = _config()
    scene = _scene(goal_x=0.08)
    stub = PushAlongStub(cfg.grid())
    ob = Obstacle([-0.085, -0.005], [0.012, 0.012])
    free = plan_push(scene, stub, cfg)
    before, _ = obstacle_clearances([ob], scene.shape.footprint, free.object_poses,
                                    np.vstack([scene.pusher_xy0, free.pusher_xy]), scene.pusher_radius)
    assert before < -5e-3  # without knowing of it, the pusher goes 5+ mm into the box
    out = plan_and_check(dataclasses.replace(scene, obstacles=(ob,)).validate(), stub, cfg)
    plan = out.plan
    assert plan.verdict == "solved" and {"obst_object", "obst_pusher", "obst_pusher_swept"} <= set(plan.constraints)
    after, inside = obstacle_clearances([ob], scene.shape.footprint, plan.object_poses,
                                        np.vstack([scene.pusher_xy0, plan.pusher_xy]), scene.pusher_radius)
    assert after > -1.5e-3 and inside == 0.0
    assert out.check.pusher_clearance == pytest.approx(after, abs=1e-9)
    assert out.check.to_json()["obstacle_hit"] == out.check.obstacle_hit
    # the recording and the picture show it
    from warp_sdf import viz
    from warp_sdf.planning.pipeline import plot_outcome, record_outcome

    rec = viz.new_recording(tmp_path / "o.rrd")
    record_outcome(rec, out, grid=cfg.grid())
    del rec
    assert "scene/obstacles" in {k.lstrip("/") for k in viz.read_recording(tmp_path / "o.rrd")}
    plot_outcome(out, tmp_path / "o.png")
    assert (tmp_path / "o.png").stat().st_size > 0


def _shooting_case(graphed, reach, device="cuda"):
    """A one-push problem with the stub model and pusher paths to shoot from: one straight path along x per entry
    of ``reach``, covering that fraction of 8 cm. Returns (config, scene, stub, node spec, paths (k, N + 1, 3))."""
    cfg = _config(max_push_phases=1, cuda_graph=graphed)
    scene = _scene(goal_x=0.08)
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(scene, stub, 1, cfg, device=device)
    N = spec.problem.step_count
    path = np.zeros((len(reach), N + 1, 3))
    path[:, :, :2] = scene.pusher_xy0
    path[:, 1:, 0] += np.linspace(0.0, 0.08, N)[None] * np.asarray(reach, dtype=np.float64)[:, None]
    return cfg, scene, stub, spec, path


def test_bench_counts_the_shooting_calls_that_fell_back_from_their_graph():
    """bench plan records how many shooting calls fell back to eager steps (the JSON's cuda_graph says only what was
    asked for): the fallback warnings are counted, other warnings are not, and all are still shown."""
    import warnings

    from warp_sdf.planning.bench import count_graph_fallbacks
    from warp_sdf.planning.push import GRAPH_FALLBACK

    def planner(n):
        for _ in range(n):
            warnings.warn(f"shoot_push: {GRAPH_FALLBACK} (RuntimeError: x); stepping eagerly", RuntimeWarning)
        warnings.warn("something else", UserWarning)
        return "plan"

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        assert count_graph_fallbacks(planner, 3) == ("plan", 3)
        assert count_graph_fallbacks(planner, 0) == ("plan", 0)
    assert sum(GRAPH_FALLBACK in str(w.message) for w in shown) == 3 and len(shown) == 5
    # the caller's filters still apply to other warnings: ignored stays ignored, an error stays an error
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", category=UserWarning)
        assert count_graph_fallbacks(planner, 2) == ("plan", 2)
    assert len(shown) == 2
    with warnings.catch_warnings():
        warnings.filterwarnings("error", category=UserWarning)
        with pytest.raises(UserWarning):
            count_graph_fallbacks(planner, 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (the graph is CUDA's)")
@pytest.mark.filterwarnings("error:shoot_push. CUDA graph capture failed:RuntimeWarning")
def test_shooting_as_a_cuda_graph_matches_the_eager_steps():
    """shoot_push with its step captured as a CUDA graph (opt-in: PushConfig.cuda_graph) and replayed gives the eager
    steps' path (float32: within rounding of the replays' reductions), and counts the replays' samples; a capture
    that falls back to eager steps fails the test (its warning is an error here)."""
    from warp_sdf.planning.push import shoot_push

    out, samples = {}, {}
    for graphed in (True, False):
        cfg, scene, stub, spec, path = _shooting_case(graphed, (1.0, 0.7))
        N = spec.problem.step_count
        stub.samples = 0
        out[graphed] = shoot_push(spec.problem, stub, scene, torch.as_tensor(path, dtype=torch.float32, device="cuda"),
                                  spec.phase_of_step, spec.phases, cfg, iterations=10).cpu().numpy()
        samples[graphed] = stub.samples
    np.testing.assert_allclose(out[True], out[False], atol=1e-5, rtol=0)
    assert not np.allclose(out[False][:, 1:, :2], path[:, 1:, :2].astype(np.float32))  # it did move the paths
    # the replays count as the eager steps do; the two warm-up steps and the capture's trace come on top
    assert samples[True] == samples[False] + 3 * 2 * N, (samples, N)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (the graph is CUDA's)")
@pytest.mark.filterwarnings("error:shoot_push. CUDA graph capture failed:RuntimeWarning")
def test_graphed_shooting_keeps_one_graphs_memory_and_gives_it_back():
    """Repeated graphed shoot_push calls reuse one memory pool (the graphs' shared pool: each capture takes the memory
    the previous graph held), so the process's reserve stays where one call left it, and release_graph_memory gives
    the pool back (no segment of a graph pool left) for planner processes sharing the card."""
    from warp_sdf.planning.push import shoot_push
    from warp_sdf.planning.solver import release_graph_memory

    cfg, scene, stub, spec, path = _shooting_case(True, (1.0,) * 4)
    start = torch.as_tensor(path, dtype=torch.float32, device="cuda")
    reserved = []
    for _ in range(3):
        shoot_push(spec.problem, stub, scene, start, spec.phase_of_step, spec.phases, cfg, iterations=3)
        torch.cuda.synchronize()
        reserved.append(torch.cuda.memory_reserved())
    assert max(reserved[1:]) <= reserved[0] + (2 << 20), reserved
    release_graph_memory()
    private = [seg for seg in torch.cuda.memory_snapshot() if tuple(seg.get("segment_pool_id", (0, 0))) != (0, 0)]
    assert not private, [(seg["segment_pool_id"], seg["total_size"]) for seg in private]
    # and a capture after the release works (a new pool)
    shoot_push(spec.problem, stub, scene, start, spec.phase_of_step, spec.phases, cfg, iterations=3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (the graph is CUDA's)")
@pytest.mark.filterwarnings("error:shoot_push. CUDA graph capture failed:RuntimeWarning")
def test_a_graphed_step_survives_the_op_caches_starting_again():
    """The shooting's graph replays right after every op cache has dropped its entries and their memory has been
    handed out again (a full cache starts again on its next miss, in a planner at any time): the graph keeps the
    cached tensors it read (_inputs.cached_tensors), so its replays still give the eager step's loss and gradient."""
    from warp_sdf import _inputs, _warp
    from warp_sdf.planning.push import _graphed_step

    grid = ws.Grid((-0.2, -0.2), (0.2, 0.2), (40, 36))
    phi = ws.sdf_box(grid, half_extents=(0.05, 0.03)).cuda()
    goal = ws.sdf_box(grid, half_extents=(0.08, 0.08)).cuda()
    off = torch.tensor([[0.01, 0.02, 0.3], [-0.02, 0.01, -0.2], [0.0, 0.03, 0.1]], device="cuda", requires_grad=True)

    def loss_of(o):
        moved = ws.transform(phi, grid, o)
        return ws.goal(moved, goal, grid) + ws.collision(phi, phi, grid, q1=o, q2=o.flip(0))

    eager = loss_of(off)
    (g_eager,) = torch.autograd.grad(eager.sum(), off)
    step = _graphed_step(loss_of, off)
    assert step is not None
    for cache in (_inputs._INDEX_CACHE, _inputs._CONSTANTS, _warp._GEO, _inputs._DERIVED):
        cache.clear()
    torch.cuda.empty_cache()
    junk = [torch.full((1 << 16,), 7, dtype=torch.int32, device="cuda") for _ in range(64)]  # reuse the freed memory
    for _ in range(2):
        loss = step()
        torch.cuda.synchronize()
        torch.testing.assert_close(loss, eager.detach(), rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(off.grad, g_eager, rtol=1e-3, atol=1e-6)
    del junk


def test_host_round_trips_finds_what_a_capture_refuses():
    """The audit the graph tests rely on sees a value read on the host, a tensor made from host data, a boolean
    mask, a nonzero and a copy across devices; plain arithmetic it lets through."""
    from warp_sdf.planning.solver import HostRoundTrips

    x = torch.randn(5)
    with HostRoundTrips() as audit:
        y = (x * 2 + 1).sum(0)
        torch.where(x > 0, x, torch.zeros_like(x)).amax()
    assert audit.found == [], audit.found
    with HostRoundTrips() as audit:
        float(y)
        torch.tensor([1.0, 2.0])
        x[x > 0]
        (x > 0).nonzero()
        bool((x > 0).any())
    names = [n for n, _ in audit.found]
    assert names.count("aten._local_scalar_dense.default") == 2
    assert "aten.lift_fresh.default" in names and "aten.nonzero.default" in names
    assert any(d.startswith("a boolean mask") for _, d in audit.found)


@pytest.mark.parametrize("push_count", [1, 2])
def test_the_solvers_step_makes_no_host_round_trip(monkeypatch, push_count):
    """What a CUDA graph of the solver's inner step captures (PushConfig.solver_graph), audited on the CPU: the push
    problem's evaluation, its one-pass Jacobian and the fixed-shape step around them wait for no value on the host
    and copy no host data in (a capture on a card refuses both, or bakes a host value into every replay). The
    graph's runner is replaced by one that runs each step under the audit; the iterates are those of the eager
    fixed-shape solver, whose points are the gathered solver's to rounding."""
    from warp_sdf.planning import solver as S

    cfg = _config(max_push_phases=2)
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(_scene(), stub, push_count, cfg, device="cpu")
    problem, x = spec.problem, spec.x0.double()
    steps = []

    class AuditedStep:
        def __init__(self, step, state, inputs=()):
            self.step, self.replays, self.failed = step, 0, None

        def __call__(self):
            with S.HostRoundTrips() as audit:
                self.step()
            steps.append(audit.found)
            return False

        def close(self):
            pass

    monkeypatch.setattr(S, "_StepGraph", AuditedStep)
    solver_cfg = dataclasses.replace(cfg.solver, outer_iterations=2)
    args = dict(x_scale=problem.x_scale(), structure=problem.structure(),
                expansion=problem.expansion() if problem._held else None, jacobian=problem.jacobian_expanded)
    audited = S.solve(lambda xe, i: problem.evaluate_expanded(xe, i), x, solver_cfg, cuda_graph=True, **args)
    assert len(steps) == int(audited.iterations.max()) > 3
    assert all(found == [] for found in steps), next(f for f in steps if f)
    eager = S.solve(lambda xe, i: problem.evaluate_expanded(xe, i), x, solver_cfg, fixed_shape=True, **args)
    gathered = S.solve(lambda xe, i: problem.evaluate_expanded(xe, i), x, solver_cfg, **args)
    assert torch.equal(audited.iterations, eager.iterations) and torch.equal(eager.iterations, gathered.iterations)
    torch.testing.assert_close(audited.x, eager.x, atol=1e-9, rtol=0)
    torch.testing.assert_close(eager.x, gathered.x, atol=1e-4, rtol=0)
    assert eager.evaluations == gathered.evaluations


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (the graph is CUDA's)")
@pytest.mark.filterwarnings("error:the solver's step has no CUDA graph:RuntimeWarning")
def test_the_solvers_step_as_a_cuda_graph_matches_the_eager_steps():
    """TrajectoryProblem.solve with its inner step captured once and replayed (cuda_graph) takes the fixed-shape eager
    solver's iterates (to float32 rounding) and counts the network samples of every replay."""
    from warp_sdf.planning import solver as S

    cfg = _config(max_push_phases=2)
    stub = PushAlongStub(cfg.grid())
    spec = build_push_problem(_scene(), stub, 2, cfg, device="cuda")
    problem, x = spec.problem, spec.x0.double()
    solver_cfg = dataclasses.replace(cfg.solver, outer_iterations=3)
    s0 = stub.samples
    eager = S.solve(lambda xe, i: problem.evaluate_expanded(xe, i), x, solver_cfg, x_scale=problem.x_scale(),
                    structure=problem.structure(), expansion=problem.expansion() if problem._held else None,
                    jacobian=problem.jacobian_expanded, fixed_shape=True)
    s1 = stub.samples
    graphed = problem.solve(x, solver_cfg, jacobian="replicated", cuda_graph=True)
    s2 = stub.samples
    n_batches = graphed.timing["graph_batches"]  # each pays one eager step (and one check replay) before replaying
    assert graphed.timing["graph_fallback"] is None
    assert graphed.timing["graph_replays"] >= int(graphed.iterations.max()) - 2 * n_batches
    assert torch.equal(graphed.iterations, eager.iterations)
    torch.testing.assert_close(graphed.x, eager.x, atol=1e-4, rtol=0)
    # the replays' samples counted: the eager solve's, and the work of the replay that checks the capture (one step)
    # and of the one row's graph the problem's solve measures
    per_step = (s1 - s0) / (int(eager.iterations.max()) + 1)
    assert 0.5 * per_step <= (s2 - s1) - (s1 - s0) <= (n_batches + 0.5) * per_step
    # solves one after the other share their graphs' memory pool (a warning, an error here, where that fails)
    again = problem.solve(x, solver_cfg, jacobian="replicated", cuda_graph=True)
    assert again.timing["graph_fallback"] is None and torch.equal(again.iterations, graphed.iterations)


def test_the_shooting_step_makes_no_host_round_trip(monkeypatch):
    """What the shooting's CUDA graph captures (PushConfig.cuda_graph), audited on the CPU: the model's open-loop
    execution of the paths, H_coll of every step, H_g and the backward pass wait for no value on the host and copy no
    host data in. The graph's maker is replaced by one that runs the step under the audit (and returns None: eager
    steps follow, as off a card)."""
    from warp_sdf.planning import push
    from warp_sdf.planning.solver import HostRoundTrips

    cfg, scene, stub, spec, path = _shooting_case(True, (1.0, 0.7), device="cpu")
    found = []

    def audited(loss_of, off):
        loss_of(off).sum().backward()  # warm: the ops' caches filled, as the graph's eager step does
        off.grad = None
        with HostRoundTrips() as audit:
            loss_of(off).sum().backward()
        found.append(audit.found)
        off.grad = None
        return None

    monkeypatch.setattr(push, "_graphed_step", audited)
    out = push.shoot_push(spec.problem, stub, scene, torch.as_tensor(path, dtype=torch.float32), spec.phase_of_step,
                          spec.phases, cfg, iterations=2)
    assert found == [[]], found
    assert out.shape == path.shape
