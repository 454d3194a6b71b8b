"""Exact goal coverage against analytic cases, and plan checking in Newton."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from warp_sdf.sim.check import goal_coverage
from warp_sdf.sim.geometry import (
    clip_convex_polygon,
    polygon_area,
    polygon_centroid,
    polygon_intersection_area,
    positive,
    transform_polygon,
    triangulate_polygon,
)


def _rect(hx, hy, cx=0.0, cy=0.0):
    return np.array([[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]])


def _l_shape(sx, sy, ax, ay):
    # outer sx x sy, arms of thickness ax (vertical arm) and ay (horizontal arm), corner at origin
    return np.array([[0, 0], [sx, 0], [sx, ay], [ax, ay], [ax, sy], [0, sy]], dtype=float)


def test_box_half_outside_goal_is_one_half():
    rng = np.random.default_rng(0)
    for _ in range(20):
        hx, hy = rng.uniform(0.02, 0.06, size=2)
        goal = _rect(1.0, 1.0, cx=1.0)  # x >= 0 half plane, in effect
        # box centred on the goal's left edge, axis-aligned or turned by a multiple of pi/2: exactly half inside
        theta = rng.integers(0, 4) * math.pi / 2
        assert goal_coverage(_rect(hx, hy), [0.0, rng.uniform(-0.2, 0.2), theta], goal) == pytest.approx(0.5, abs=1e-12)
        # any rotation keeps it half by point symmetry about the centre on the edge line
        assert goal_coverage(_rect(hx, hy), [0.0, 0.0, rng.uniform(-math.pi, math.pi)], goal) == pytest.approx(0.5, abs=1e-12)


def test_rotated_square_corner_cases():
    # a unit-half square rotated 45 deg whose centre sits on a goal edge: half
    sq = _rect(0.05, 0.05)
    goal = _rect(0.1, 0.1, cx=0.1, cy=0.0)
    assert goal_coverage(sq, [0.0, 0.0, math.pi / 4], goal) == pytest.approx(0.5, abs=1e-12)
    # diamond (45 deg square) with its centre on a goal corner: a quarter
    goal_q = _rect(0.2, 0.2, cx=0.2, cy=0.2)
    assert goal_coverage(sq, [0.0, 0.0, math.pi / 4], goal_q) == pytest.approx(0.25, abs=1e-12)
    # diamond shifted so only its right tip (a triangle of height d) is inside x >= 0:
    # the tip beyond the edge has area d^2 (half-diagonal a*sqrt2, shift s: d = a*sqrt2 - s)
    a = 0.05
    s = 0.03
    d = a * math.sqrt(2) - s
    expect = d * d / (4 * a * a)
    goal_far = _rect(1.0, 1.0, cx=1.0)
    assert goal_coverage(sq, [-s, 0.0, math.pi / 4], goal_far) == pytest.approx(expect, rel=1e-12)
    # fully inside / fully outside
    assert goal_coverage(sq, [0.5, 0.0, 0.3], goal_far) == pytest.approx(1.0, abs=1e-12)
    assert goal_coverage(sq, [-0.5, 0.0, 0.3], goal_far) == 0.0


def test_l_shape_against_box_goal_matches_piecewise_formula():
    L = _l_shape(0.1, 0.08, 0.03, 0.02)
    area = 0.1 * 0.02 + 0.03 * (0.08 - 0.02)
    assert polygon_area(L) == pytest.approx(area, rel=1e-12)
    assert sum(polygon_area(t) for t in triangulate_polygon(L)) == pytest.approx(area, rel=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(20):
        c = rng.uniform(-0.02, 0.12)  # goal x >= c
        goal = _rect(1.0, 1.0, cx=1.0 + c)
        # piecewise: horizontal arm [0,0.1]x[0,0.02], vertical arm [0,0.03]x[0.02,0.08]
        inside = 0.02 * np.clip(0.1 - c, 0, 0.1) + 0.06 * np.clip(0.03 - c, 0, 0.03)
        assert goal_coverage(L, [0, 0, 0], goal) == pytest.approx(min(1.0, inside / area), abs=1e-12)


def test_coverage_is_rigid_invariant_and_agrees_with_dense_sampling():
    rng = np.random.default_rng(2)
    L = _l_shape(0.1, 0.1, 0.04, 0.035) - np.array([0.04, 0.04])
    goal = np.array([[0.0, -0.05], [0.09, -0.04], [0.1, 0.06], [-0.02, 0.07]])  # convex quad
    for _ in range(5):
        pose = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(-math.pi, math.pi)])
        cov = goal_coverage(L, pose, goal)
        # moving both by the same rigid motion leaves the value unchanged
        g = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)])
        goal_moved = transform_polygon(goal, g)
        obj_world = transform_polygon(L, pose)
        obj_moved = transform_polygon(obj_world, g)
        assert polygon_intersection_area(obj_moved, goal_moved) / abs(polygon_area(obj_moved)) == pytest.approx(
            cov, abs=1e-12)
        # Monte Carlo sanity (independent method): 200k points, 3 sigma ~ 0.0034
        pts = rng.uniform(obj_world.min(0), obj_world.max(0), size=(200_000, 2))
        in_obj = _inside(pts, obj_world)
        in_goal = _inside(pts, goal)
        assert (in_obj & in_goal).sum() / in_obj.sum() == pytest.approx(cov, abs=0.006)


def _inside(pts, poly):
    # even-odd ray casting, independent of the clipping code
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), bool)
    n = len(poly)
    for i in range(n):
        x0, y0 = poly[i]
        x1, y1 = poly[(i + 1) % n]
        cond = (y0 > y) != (y1 > y)
        xint = x0 + (y - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1.0)
        inside ^= cond & (x < xint)
    return inside


def test_clip_and_bad_input():
    tri = np.array([[0, 0], [1, 0], [0, 1.0]])
    sq = _rect(0.25, 0.25, 0.25, 0.25)
    assert polygon_area(clip_convex_polygon(tri, sq)) == pytest.approx(0.25)
    assert len(clip_convex_polygon(tri, _rect(0.1, 0.1, 5, 5))) == 0
    with pytest.raises(ValueError, match="footprint_body"):
        goal_coverage(np.zeros((2, 2)), [0, 0, 0], sq)
    with pytest.raises(ValueError, match="pose"):
        goal_coverage(tri, [0, 0], sq)
    with pytest.raises(ValueError, match="goal_polygon"):
        goal_coverage(tri, [0, 0, 0], [[0, 0], [1, 1]])


def test_triangulation_indices_centroid_and_positive():
    L = _l_shape(0.1, 0.08, 0.03, 0.02)
    # clockwise input, a repeated vertex and a collinear middle vertex
    messy = np.concatenate([L[:1], L[:1], [[0.05, 0.0]], L[1:]])[::-1]
    idx = triangulate_polygon(messy, return_indices=True)
    tris = triangulate_polygon(messy)
    np.testing.assert_array_equal(messy[idx], tris)
    assert sum(polygon_area(t) for t in tris) == pytest.approx(polygon_area(L), rel=1e-12)
    assert all(polygon_area(t) > 0 for t in tris)  # counter-clockwise
    assert len(tris) == len(L) - 2  # the repeated and the collinear vertex are in no triangle
    # for a prism's caps every vertex (but a repeat) must be in some triangle
    caps = triangulate_polygon(messy, return_indices=True, keep_all_vertices=True)
    assert len(np.unique(caps)) == len(messy) - 1 and len(caps) == len(messy) - 3
    assert sum(polygon_area(t) for t in messy[caps]) == pytest.approx(polygon_area(L), rel=1e-12)
    # the L's centroid from its two rectangles
    a1, c1 = 0.1 * 0.02, np.array([0.05, 0.01])
    a2, c2 = 0.03 * 0.06, np.array([0.015, 0.05])
    np.testing.assert_allclose(polygon_centroid(L), (a1 * c1 + a2 * c2) / (a1 + a2), rtol=1e-12)
    np.testing.assert_allclose(polygon_centroid(L[::-1]), polygon_centroid(L), rtol=1e-12)
    assert positive("r", np.float32(0.5), "m") == 0.5
    with pytest.raises(ValueError, match=r"r must be a positive finite number \[m\]"):
        positive("r", -1, "m")
    with pytest.raises(ValueError, match="r must"):
        positive("r", float("nan"))
    with pytest.raises(TypeError, match="r must be a number"):
        positive("r", "0.1")
    with pytest.raises(TypeError, match="r must be a number"):
        positive("r", True)


# ---------------------------------------------------------------------------- in Newton


def test_untouched_box_half_in_goal_scores_half():
    """A plan that never reaches the object: it stays put, so the score is the analytic 0.5."""
    from warp_sdf.sim import check_push_plan, shapes

    box = shapes.box_shape(0.08, 0.05, 0.06)
    goal = shapes.goal_region(center=(0.075, 0.0))  # left edge at x = 0, through the box centre
    far = np.column_stack([np.full(6, -0.3), np.linspace(-0.3, -0.25, 6)])
    res = check_push_plan({"shape": box, "pusher_radius": 0.02, "object_pose0": (0.0, 0.0, 0.0), "goal": goal}, far)
    assert not res.contact.any()
    np.testing.assert_allclose(res.final_pose, [0.0, 0.0, 0.0], atol=1e-4)  # creep bound
    assert res.coverage == pytest.approx(0.5, abs=2e-3)
    assert res.coverage == pytest.approx(goal_coverage(box.footprint, res.final_pose, goal.polygon), abs=1e-12)


def test_push_into_goal_through_centre():
    from warp_sdf.sim import check_push_plan, shapes

    box = shapes.box_shape(0.06, 0.06, 0.06)
    goal = shapes.goal_region(center=(0.2, 0.0))
    r = 0.015
    x0 = -0.03 - r - 0.005
    plan = np.column_stack([x0 + 0.01 * np.arange(1, 21), np.zeros(20)])  # 0.2 m along +x through the centre
    res = check_push_plan({"shape": box, "pusher_radius": r, "object_pose0": (0.0, 0.0, 0.0), "goal": goal}, plan,
                          pusher_xy0=(x0, 0.0))
    assert res.contact.sum() >= 10
    # pushed through its centre: it moves along +x without turning, ending just ahead of the pusher
    assert abs(res.final_pose[1]) < 2e-3 and abs(res.final_pose[2]) < 0.02
    assert res.final_pose[0] == pytest.approx(plan[-1, 0] + r + 0.03, abs=0.01)
    # exact coverage from that final pose: the box spans [x - 0.03, x + 0.03], the goal starts at 0.125
    x = res.final_pose[0]
    assert res.coverage == pytest.approx(goal_coverage(box.footprint, res.final_pose, goal.polygon), abs=1e-12)
    assert res.coverage == pytest.approx(np.clip((x + 0.03 - 0.125) / 0.06, 0, 1), abs=0.03)
    assert res.coverage_per_step[0] == 0.0 and res.coverage > 0.5


def _through_handle_pose(mug, hook, frac=0.6):
    """A mug pose whose handle hole is threaded on the bar (yaw 90 deg: hole normal along the bar)."""
    pl = hook.bar_polyline()
    p = pl[0] + frac * (pl[1] - pl[0])
    r_mid = mug.body_radius - 0.5 * mug.wall_thickness
    hole_body = np.array([r_mid + 0.5 * mug.handle_arc_radius, 0.0, mug.handle_height])
    # yaw +90: body x -> world y, body y -> world -x
    hole_world = np.array([-hole_body[1], hole_body[0], hole_body[2]])
    s = math.sin(math.pi / 4)
    return np.array([*(p - hole_world), 0.0, 0.0, s, s])


def test_check_hang_plan_labels():
    from warp_sdf.sim import check_hang_plan, shapes

    mug = shapes.sample_mug(11)
    hook = shapes.HookShape("straight", post_height=0.35, post_radius=0.01, bar_height=0.31, bar_length=0.14,
                            bar_radius=0.004, bar_tilt=math.radians(15))
    threaded = _through_handle_pose(mug, hook)
    inside_post = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0])  # overlaps the post
    beside = np.array([0.1, 0.25, 0.3, 0.0, 0.0, 0.0, 1.0])  # nothing below but the ground
    res = check_hang_plan(mug, hook, np.stack([threaded, inside_post, beside]))
    np.testing.assert_array_equal(res.collision_free, [True, False, True])
    np.testing.assert_array_equal(res.success, [True, False, False])
    np.testing.assert_array_equal(res.by_handle, [True, False, False])  # threaded, and still at rest
    assert res.final_pose[0, 2] > 0.15 and res.final_pose[2, 2] < 0.1  # held high vs on the floor
    one = res.take(1)  # the planner keeps its chosen restart's outcome this way
    assert one.success.shape == (1,) and not one.collision_free[0] and np.isnan(one.final_pose[0]).all()
    np.testing.assert_array_equal(res.take(np.array([2, 0])).success, [False, True])


def test_check_cli_push_and_hang(tmp_path):
    from warp_sdf import cli, viz

    plan = {"task": "push", "shape": {"kind": "box", "params": {"size_x": 0.06, "size_y": 0.06}, "height": 0.06},
            "pusher_radius": 0.015, "object_pose0": [0.0, 0.0, 0.0], "goal": {"center": [0.2, 0.0]},
            "pusher_xy0": [-0.05, 0.0], "pusher_xy": [[-0.05 + 0.01 * k, 0.0] for k in range(1, 13)], "dt": 0.1}
    (tmp_path / "push.json").write_text(json.dumps(plan))
    assert cli.main(["check", "push", "--plan", str(tmp_path / "push.json"), "--rerun", str(tmp_path / "c.rrd"),
                     "--json", str(tmp_path / "out.json")]) == 0
    out = json.loads((tmp_path / "out.json").read_text())
    data = viz.read_recording(tmp_path / "c.rrd")
    cov = data["/check/push/plots/coverage"]
    last = cov["Scalars:scalars"][int(np.argmax(cov["step"]))][0]
    assert last == pytest.approx(out["coverage"], abs=1e-12)
    assert "/check/push/sdf/object" in data and "/check/push/world/goal" in data
    assert json.loads(data["/config"]["TextDocument:text"][0][0])["pusher_radius"] == 0.015

    hang = {"task": "hang", "mug": {"seed": 11}, "hook": {"seed": 4}, "mug_pose": [0.0, 0.0, 0.2, 0, 0, 0, 1]}
    (tmp_path / "hang.json").write_text(json.dumps(hang))
    assert cli.main(["check", "hang", "--plan", str(tmp_path / "hang.json"), "--json", str(tmp_path / "h.json")]) == 0
    # strict JSON: the start in collision has no final pose, written null (never a bare NaN)
    h = json.loads((tmp_path / "h.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert h["collision_free"] == [False] and h["success"] == [False]  # inside the post
    assert h["final_pose"] == [[None] * 7]
    assert (tmp_path / "h.json").stat().st_mode & 0o777 == 0o666 & ~_umask()
    bad = dict(plan)
    del bad["goal"]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert cli.main(["check", "push", "--plan", str(tmp_path / "bad.json")]) == 2
    assert cli.main(["check", "hang", "--plan", str(tmp_path / "push.json")]) == 2  # a push plan


def _umask():
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_plan_file_errors_name_the_file(tmp_path):
    from warp_sdf.errors import UsageError, WarpSdfError
    from warp_sdf.sim.check import PlanError, load_plan

    cases = {"missing.json": (None, "does not exist"),
             "broken.json": ('{"task": "push", "shape": ', "not valid JSON: Expecting value at line 1"),
             "list.json": ("[1, 2]", "a JSON object with task 'push' or 'hang'"),
             "nogoal.json": (json.dumps({"task": "push", "shape": {"seed": 1}, "pusher_radius": 0.02,
                                         "object_pose0": [0, 0, 0], "pusher_xy": [[0, 0]]}), "missing 'goal'"),
             "badbox.json": (json.dumps({"task": "push", "shape": {"kind": "box", "params": {"size_x": 0.1}},
                                         "pusher_radius": 0.02, "object_pose0": [0, 0, 0], "goal": {"center": [0, 0]},
                                         "pusher_xy": [[0, 0]]}), "size_y"),
             "badmug.json": (json.dumps({"task": "hang", "mug": {"radius": 1}, "hook": {"seed": 1},
                                         "mug_pose": [0, 0, 0, 0, 0, 0, 1]}), "radius")}
    for name, (text, message) in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(PlanError, match=message) as e:
            load_plan(path)
        assert str(path) in str(e.value)
        assert isinstance(e.value, UsageError) and isinstance(e.value, WarpSdfError)


def test_the_example_plans_in_the_datasets_doc_succeed(tmp_path):
    import re
    from pathlib import Path

    from warp_sdf import cli

    doc = (Path(__file__).resolve().parents[1] / "docs" / "datasets.md").read_text()
    section = doc[doc.index("## Plan files"):]
    plans = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", section, flags=re.S)]
    assert [p["task"] for p in plans] == ["push", "hang"]
    for plan in plans:
        (tmp_path / "plan.json").write_text(json.dumps(plan))
        assert cli.main(["check", plan["task"], "--plan", str(tmp_path / "plan.json"),
                         "--json", str(tmp_path / "out.json")]) == 0
        out = json.loads((tmp_path / "out.json").read_text())
        if plan["task"] == "push":
            assert out["coverage"] > 0.99 and out["contact_steps"] > 5
        else:
            assert out["collision_free"] == [True] and out["success"] == [True] and out["by_handle"] == [True]


def test_an_obstacle_stops_the_object_in_newton_and_the_check_measures_clearance():
    from warp_sdf.planning.scenes import Obstacle
    from warp_sdf.sim import check_push_plan, push_episode, shapes

    box = shapes.box_shape(0.06, 0.06, 0.05)
    p0 = np.array([-0.06, 0.0])
    ob = Obstacle([0.135, 0.0], [0.02, 0.05])  # its face at x = 0.115
    for stop, blocked in ((0.03, False), (0.05, True)):
        path = np.stack([np.linspace(-0.06, stop, 11)[1:], np.zeros(10)], 1)
        free = push_episode(box, 0.02, path, (0, 0, 0), pusher_xy0=p0)
        with_ob = push_episode(box, 0.02, path, (0, 0, 0), pusher_xy0=p0, obstacles=[ob])
        if blocked:  # the free push ends with the box 1.5 cm into the obstacle's place
            assert free[-1, 0] > 0.099 and with_ob[-1, 0] < free[-1, 0] - 0.005
        else:  # a push that ends short of it is not changed at all
            np.testing.assert_allclose(with_ob, free, atol=1e-9)
    scene = {"shape": box, "pusher_radius": 0.02, "object_pose0": np.zeros(3),
             "goal": shapes.goal_region(center=(0.1, 0.0)), "obstacles": [ob]}
    res = check_push_plan(scene, path, pusher_xy0=p0)
    assert res.pusher_clearance == pytest.approx(0.115 - 0.05 - 0.02) and not res.obstacle_hit
    into = check_push_plan(scene, np.stack([np.linspace(-0.06, 0.12, 11)[1:], np.zeros(10)], 1), pusher_xy0=p0)
    assert into.pusher_clearance == pytest.approx(0.115 - 0.12 - 0.02) and into.obstacle_hit
    assert check_push_plan(dict(scene, obstacles=[]), path, pusher_xy0=p0).to_json().get("obstacle_hit") is None


def test_newton_probe_is_deterministic_and_exercises_contact():
    """The evaluation rows' Newton fingerprint: the same pose twice in one process (so two machines' probes can be
    compared), after a push that moves and turns the object (a probe without contact would not tell executions
    apart), and it changes with the physics (one more XPBD iteration moves it)."""
    from warp_sdf.sim.check import newton_probe
    from warp_sdf.sim.tasks import PushTask

    from warp_sdf.sim.check import NEWTON_PROBE_REFERENCE, newton_matches_reference

    a, b = newton_probe(), newton_probe()
    assert a == b and len(a) == 3
    # this machine's Newton is the one docs/results.md's checks ran in (a physics change, or a Newton or Warp
    # build that executes differently, shows here first)
    assert newton_matches_reference(a), f"Newton probe {a} != reference {NEWTON_PROBE_REFERENCE}"
    assert np.hypot(a[0], a[1]) > 0.02 and abs(a[2]) > 0.1
    orig = PushTask.scene_config
    try:
        PushTask.scene_config = lambda self, **o: orig(self, **{"iterations": 5, **o})
        c = newton_probe()
    finally:
        PushTask.scene_config = orig
    assert max(abs(x - y) for x, y in zip(a, c)) > 1e-5 and not newton_matches_reference(c)
