"""Physical sanity of the Newton scenes: pushing (translation, torque sign and mirror symmetry,
rest without creep, contact flags) and hanging (held, falls beside, start in collision),
determinism, and batched worlds equal to single worlds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from warp_sdf import sim
from warp_sdf.sim import scenes as SC
from warp_sdf.sim import shapes as S

BOX = S.box_shape(0.10, 0.06, 0.06)
R_PUSHER = 0.02
T = 15


def _straight_push(offset_y: float, steps: int = T, speed: float = 0.1, dt: float = 0.1):
    """Pusher starting 1 cm behind the box's -x face, moving along +x at ``speed`` [m/s]."""
    x0 = -0.05 - R_PUSHER - 0.01
    xs = x0 + speed * dt * np.arange(1, steps + 1)
    return np.array([x0, offset_y]), np.column_stack([xs, np.full(steps, offset_y)])


# ---------------------------------------------------------------------------------- pushing


def test_centre_push_translates_without_turning():
    start, path = _straight_push(0.0)
    poses, touch = sim.push_episode(BOX, R_PUSHER, path, (0.0, 0.0, 0.0), pusher_xy0=start, return_contact=True)
    assert poses.shape == (T, 3) and touch.shape == (T,)
    # the box leaves with the pusher: travel minus the initial 1 cm gap, to 1 mm
    travel = path[-1, 0] - start[0]
    assert poses[-1, 0] == pytest.approx(travel - 0.01, abs=1e-3)
    assert abs(poses[-1, 1]) < 1e-5
    assert np.abs(poses[:, 2]).max() < 1e-4
    # touching from the first step on (the 1 cm gap closes within it)
    assert touch.all()
    # quasi-static: the box's rear face stays within 2 mm of the pusher's front
    gap = (poses[:, 0] - 0.05) - (path[:, 0] + R_PUSHER)
    assert np.abs(gap).max() < 2e-3


def test_off_centre_push_turns_with_the_torque_and_mirrors():
    off = 0.02
    s_up, p_up = _straight_push(+off)
    s_dn, p_dn = _straight_push(-off)
    up = sim.push_episode(BOX, R_PUSHER, p_up, (0.0, 0.0, 0.0), pusher_xy0=s_up)
    dn = sim.push_episode(BOX, R_PUSHER, p_dn, (0.0, 0.0, 0.0), pusher_xy0=s_dn)
    # force +x applied at y = +off: torque r x F has z-component -off * F < 0 (clockwise)
    assert up[-1, 2] < -0.1
    assert dn[-1, 2] > 0.1
    # mirror symmetry about the x-axis: x equal, y and theta opposite
    np.testing.assert_allclose(up[:, 0], dn[:, 0], atol=1e-5)
    np.testing.assert_allclose(up[:, 1], -dn[:, 1], atol=1e-5)
    np.testing.assert_allclose(up[:, 2], -dn[:, 2], atol=1e-5)
    # a larger offset turns faster
    s2, p2 = _straight_push(0.025)
    up2 = sim.push_episode(BOX, R_PUSHER, p2, (0.0, 0.0, 0.0), pusher_xy0=s2)
    assert up2[5, 2] < up[5, 2] < 0


def test_untouched_object_stays_at_rest():
    """Creep bound: 5 s with the pusher at least 15 cm away leaves the object within 1e-4 m and
    1e-4 rad of its start (the settling onto the table in the first substeps), and it does not
    move at all after the first control step (untouched objects slower than 5 mm/s sleep)."""
    shapes = [BOX, S.l_shape(0.1, 0.08, 0.04, 0.03, 0.05)]
    poses0 = np.array([[0.05, -0.1, 0.3], [-0.1, 0.1, -1.0]])
    steps = 50
    path = np.zeros((2, steps, 2))
    path[:, :, 0] = 0.3
    path[:, :, 1] = np.linspace(-0.3, 0.3, steps)[None]
    poses, touch = sim.push_episodes(shapes, [0.02, 0.015], path, poses0, pusher_xy0=path[:, 0])
    assert not touch.any()
    drift = np.abs(poses - poses0[:, None, :])
    assert drift[..., :2].max() < 1e-4
    assert drift[..., 2].max() < 1e-4
    np.testing.assert_array_equal(poses[:, 1:], np.broadcast_to(poses[:, 1:2], poses[:, 1:].shape))


def test_contact_flag_switches_on_at_touch():
    start = np.array([-0.2, 0.0])
    xs = -0.2 + 0.01 * np.arange(1, 16)  # 1 cm per step; the surfaces meet at x = -0.07
    path = np.column_stack([xs, np.zeros_like(xs)])
    poses, touch = sim.push_episode(BOX, R_PUSHER, path, (0.0, 0.0, 0.0), pusher_xy0=start, return_contact=True)
    first = int(np.argmax(touch))
    assert xs[first] + R_PUSHER >= -0.05 - 1e-3  # touching only once the pusher reaches the face
    assert xs[first - 1] + R_PUSHER < -0.05 - 1e-3
    assert touch[first:].all() and not touch[:first].any()
    assert np.abs(poses[:first] - 0.0).max() < 1e-5  # untouched until then


@pytest.mark.slow
def test_trimesh_input_matches_push_shape():
    """A trimesh box (convex hull collision) behaves like the PushShape box (box primitive)."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.06))
    mesh.apply_translation((0.0, 0.0, 0.03))  # origin at the bottom: set down by its lowest point
    start, path = _straight_push(0.015)
    a = sim.push_episode(BOX, R_PUSHER, path, (0.0, 0.0, 0.0), pusher_xy0=start)
    b = sim.push_episode(mesh, R_PUSHER, path, (0.0, 0.0, 0.0), pusher_xy0=start)
    np.testing.assert_allclose(a[:, :2], b[:, :2], atol=2e-3)
    np.testing.assert_allclose(a[:, 2], b[:, 2], atol=0.03)


def test_push_is_deterministic_and_batched_equals_single():
    rng = np.random.default_rng(0)
    shapes = [S.sample_push_shape(rng) for _ in range(3)]
    radii = [S.sample_pusher_radius(rng) for _ in range(3)]
    poses0 = np.column_stack([rng.uniform(-0.05, 0.05, (3, 2)), rng.uniform(-np.pi, np.pi, 3)])
    ang = rng.uniform(-np.pi, np.pi, 3)
    start = poses0[:, :2] + 0.13 * np.column_stack([np.cos(ang), np.sin(ang)])
    direction = (poses0[:, :2] - start) / np.linalg.norm(poses0[:, :2] - start, axis=1, keepdims=True)
    path = start[:, None] + 0.012 * np.arange(1, 13)[None, :, None] * direction[:, None]
    batched, tb = sim.push_episodes(shapes, radii, path, poses0, pusher_xy0=start)
    again, ta = sim.push_episodes(shapes, radii, path, poses0, pusher_xy0=start)
    np.testing.assert_array_equal(batched, again)
    np.testing.assert_array_equal(tb, ta)
    assert tb.any(axis=1).all()  # every scene is actually pushed
    for i in range(3):
        single, ts = sim.push_episode(shapes[i], radii[i], path[i], poses0[i], pusher_xy0=start[i],
                                      return_contact=True)
        np.testing.assert_allclose(single, batched[i], atol=1e-5)
        np.testing.assert_array_equal(ts, tb[i])


def test_push_batch_step_api_and_errors():
    batch = SC.PushBatch([BOX, BOX], 0.02, np.zeros((2, 3)), np.array([[-0.2, 0.0], [0.2, 0.0]]))
    p, c = batch.step(np.array([[-0.19, 0.0], [0.19, 0.0]]))
    assert p.shape == (2, 3) and c.shape == (2,) and not c.any()
    np.testing.assert_allclose(batch.pusher_xy, [[-0.19, 0.0], [0.19, 0.0]])
    assert batch.time == pytest.approx(0.1)
    with pytest.raises(ValueError, match="pusher_xy"):
        batch.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="pusher_xy"):
        sim.push_episode(BOX, 0.02, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="object_pose0"):
        sim.push_episode(BOX, 0.02, np.zeros((4, 2)), object_pose0=(0.0, 0.0))
    with pytest.raises(TypeError, match="shape"):
        sim.push_episode("box", 0.02, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="pusher_radii"):
        sim.push_episode(BOX, -0.02, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="substeps"):
        SC.PushSceneConfig(substeps=0)


def test_pusher_starting_inside_the_object_is_refused():
    half = 0.5 * BOX.params["size_x"]
    r = 0.02
    touching = np.array([[-(half + r) + 0.0005, 0.0]])  # 0.5 mm deep: touching, allowed
    SC.PushBatch([BOX], r, np.zeros((1, 3)), touching)
    inside = np.array([[-(half + r) + 0.0005, 0.0], [-(half + r) + 0.01, 0.0]])
    with pytest.raises(ValueError, match=r"inside its object in world\(s\) \[1\]"):
        SC.PushBatch([BOX, BOX], r, np.zeros((2, 3)), inside)
    from warp_sdf.errors import UsageError

    with pytest.raises(UsageError, match="inside its object"):  # one line from the CLI, exit status 2
        sim.push_episode(BOX, r, np.zeros((3, 2)), pusher_xy0=(0.0, 0.0))


# ---------------------------------------------------------------------------------- hanging

HOOK = S.HookShape("straight", post_height=0.35, post_radius=0.01, bar_height=0.30, bar_length=0.15,
                   bar_radius=0.005, bar_tilt=0.0)
MUG = S.MugShape(body_radius=0.04, body_height=0.09, wall_thickness=0.005, handle_arc_radius=0.03,
                 handle_tube_radius=0.005, handle_half_angle=math.radians(90), handle_height=0.0)
# mug frame x (the handle) -> world -y, so the handle's plane is across the bar (world x)
Q_ACROSS = np.array([0.0, 0.0, -math.sin(math.pi / 4), math.cos(math.pi / 4)])


def _rot(q, v):
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _hole(mug):
    c = mug.handle_center
    return np.array([0.5 * (mug.body_radius + c[0] + mug.handle_arc_radius - mug.handle_tube_radius), 0.0, c[2]])


def _threaded_pose(mug, bar_point):
    """Mug pose whose handle hole is centred on ``bar_point`` (the bar through the handle)."""
    p = np.asarray(bar_point) - _rot(Q_ACROSS, _hole(mug))
    return np.r_[p, Q_ACROSS]


def test_hang_held_beside_falls_overlap_fails():
    bar = np.array([0.1, 0.0, 0.30])
    on_bar = _threaded_pose(MUG, bar)
    beside = on_bar + np.r_[0.0, 0.12, 0.0, 0, 0, 0, 0]
    # the wall of the mug straight through the bar
    overlap = np.r_[bar - _rot(Q_ACROSS, np.array([MUG.body_radius - 0.0025, 0.0, 0.0])), Q_ACROSS]
    res = sim.hang_tests(MUG, HOOK, np.stack([on_bar, beside, overlap]))
    np.testing.assert_array_equal(res.success, [True, False, False])
    np.testing.assert_array_equal(res.start_collision_free, [True, True, False])
    np.testing.assert_array_equal(res.by_handle, [True, False, False])
    np.testing.assert_array_equal(res.settled, [True, False, False])
    # decided: at rest on the bar after the rest window, on the ground within a second, at once
    cfg = SC.HangSceneConfig()
    assert cfg.rest_time <= res.time[0] < cfg.settle_time and 0 < res.time[1] < 1.0 and res.time[2] == 0.0
    # held: it dropped onto the bar (handle top on the bar), well above the ground
    assert res.lowest_z[0] > 0.15
    # still threaded: in the final mug frame the bar point lies inside the handle's arc
    fq = res.final_pose[0]
    conj = fq[3:] * np.array([-1, -1, -1, 1.0])
    bar_in_mug = _rot(conj, bar - fq[:3])
    rel = bar_in_mug - MUG.handle_center
    assert math.hypot(rel[0], rel[2]) < MUG.handle_arc_radius - MUG.handle_tube_radius
    assert abs(rel[1]) < MUG.handle_tube_radius
    # beside: on the ground
    assert abs(res.lowest_z[1]) < 1e-3
    assert sim.hang_test(MUG, HOOK, on_bar) is True
    assert sim.hang_test(MUG, HOOK, overlap) is False


# Drops of a 30-scene probe of the paper hang config (seed 11, 10 scenes per shard, made with the
# 1 s rule of the datasets before the rest test): (shard, scene in shard, pose), and the labels that
# simulating 20 s without a rest test confirms. The first three are the 1 s rule's errors: held at
# 1 s, they slide off later (at about 2.5, 6 and 7 s).
PROBE = [
    (0, 2, [0.10101290792226791, 0.0054734498262405396, 0.5032528042793274, -0.9187451004981995,
            -0.1873607635498047, -0.3389832675457001, -0.07677051424980164], False),
    (1, 3, [0.1569385677576065, -0.03235712647438049, 0.4744206666946411, 0.10171166807413101,
            -0.9649151563644409, -0.22922657430171967, -0.07777298241853714], False),
    (2, 1, [0.19051790237426758, 0.005974635481834412, 0.32024338841438293, 0.43390384316444397,
            -0.8510557413101196, -0.026301022619009018, 0.2945161759853363], False),
    (0, 5, [0.14748577773571014, 0.026817811653017998, 0.43377894163131714, 0.45456597208976746,
            0.8871282339096069, 0.06074896082282066, 0.051796190440654755], True),
    (0, 8, [0.12180269509553909, 0.03220643103122711, 0.3187887668609619, -0.24175918102264404,
            0.8059505224227905, -0.5178042054176331, 0.15451565384864807], True),
    (2, 8, [0.09407415241003036, -0.0054215132258832455, 0.36532390117645264, 0.34850817918777466,
            0.6363015174865723, -0.4220004379749298, -0.5436709523200989], True),
    (0, 0, [0.10951801389455795, 0.0034189478028565645, 0.33401980996131897, -0.492185115814209,
            -0.6067108511924744, 0.16871780157089233, 0.600990891456604], True),
    (0, 1, [0.09043058753013611, 0.015776023268699646, 0.3946503698825836, 0.17767634987831116,
            -0.8792145252227783, -0.1407500058412552, 0.4190494120121002], True),
    (0, 2, [0.06899328529834747, -0.028331980109214783, 0.31777694821357727, 0.790730357170105,
            -0.590749979019165, -0.11370592564344406, 0.11327344924211502], False),
    (1, 3, [0.09417006373405457, -0.044315919280052185, 0.4530109167098999, 0.4827539026737213,
            -0.6242203116416931, -0.6081633567810059, -0.08622642606496811], False),
]


@pytest.mark.slow
def test_hang_label_waits_for_rest_and_a_longer_settle_changes_no_label():
    from warp_sdf.sim import datagen

    pairs, ml, hl = {}, [], []
    for shard, scene, _, _ in PROBE:
        if (shard, scene) not in pairs:
            rng = datagen.hang_pair_rng(11, datagen.ShardTask(shard, "train", 10 * shard, 10), scene, 0)
            pairs[shard, scene] = (S.sample_mug(rng), S.sample_hook(rng))
        ml.append(pairs[shard, scene][0])
        hl.append(pairs[shard, scene][1])
    poses = np.array([p for _, _, p, _ in PROBE])
    want = np.array([w for *_, w in PROBE])
    res = sim.hang_tests(ml, hl, poses)
    np.testing.assert_array_equal(res.success, want)
    np.testing.assert_array_equal(res.by_handle, [False] * 4 + [True] + [False] * 5)  # 1 of 5 by the handle
    # a longer settle (twice the time limit and the rest window) changes no label
    cfg = SC.HangSceneConfig()
    longer = sim.hang_tests(ml, hl, poses, config=replace(cfg, settle_time=2 * cfg.settle_time,
                                                          rest_time=2 * cfg.rest_time))
    np.testing.assert_array_equal(longer.success, res.success)
    np.testing.assert_array_equal(longer.by_handle, res.by_handle)
    # the rule of the datasets before (judged after 1 s) calls the three sliding mugs held
    before = sim.hang_tests(ml, hl, poses, config=SC.HangSceneConfig(rest_speed=0, settle_time=1.0))
    np.testing.assert_array_equal(before.success, [True] * 8 + [False] * 2)


def test_handle_threaded_is_the_hook_through_the_handle_loop():
    bar = np.array([0.1, 0.0, 0.30])
    on_bar = _threaded_pose(MUG, bar)
    np.testing.assert_array_equal(SC.handle_threaded(MUG, HOOK, on_bar[None]), [True])
    # moved off the bar in any direction (beyond the hole), or turned so the loop's plane holds the bar
    moves = [np.r_[0.0, 0.0, 0.04], np.r_[0.0, 0.0, -0.04], np.r_[0.0, 0.08, 0.0], np.r_[0.3, 0.0, 0.0]]
    off = [on_bar + np.r_[m, 0, 0, 0, 0] for m in moves]
    turned = np.r_[on_bar[:3], 0.0, 0.0, 0.0, 1.0]
    # sliding along the bar keeps it threaded (the bar runs along the hole's axis)
    along = on_bar + np.r_[0.02, 0.0, 0.0, 0, 0, 0, 0]
    got = SC.handle_threaded(MUG, HOOK, np.stack([*off, turned, along, np.full(7, np.nan)]))
    np.testing.assert_array_equal(got, [False] * 5 + [True, False])
    # the hook's post counts too: a mug threaded on the post
    h = _hole(MUG)  # turned +90 degrees about x: the loop lies flat, the hole (hx, 0, hz) goes to (hx, -hz, 0)
    post = np.r_[-h[0], h[2], 0.2, np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]
    assert SC.handle_threaded(MUG, HOOK, post[None])[0]
    assert not SC.handle_threaded(MUG.mesh(), HOOK, on_bar[None])[0]  # meshes: no handle to test


def test_ring_trimesh_hangs_on_bar_and_falls_beside():
    """A torus ring as a plain trimesh: the voxel-box decomposition keeps its hole open."""
    ring = trimesh.creation.torus(major_radius=0.03, minor_radius=0.005, major_sections=48, minor_sections=16)
    # torus axis z; stand it up so the bar (world x) passes through the hole: axis -> world x
    q = np.array([0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)])
    on_bar = np.r_[0.1, 0.0, 0.30, q]  # ring centre on the bar
    beside = np.r_[0.1, 0.10, 0.30, q]
    cfg = SC.HangSceneConfig(voxel_pitch=0.0025)
    res = sim.hang_tests(ring, HOOK, np.stack([on_bar, beside]), config=cfg)
    np.testing.assert_array_equal(res.start_collision_free, [True, True])
    np.testing.assert_array_equal(res.success, [True, False])
    # hanging by its inner edge: the centre sits one inner radius (plus the bar's radius) below
    # the bar, to within a voxel
    assert res.final_pose[0, 2] == pytest.approx(0.30 - (0.03 - 0.005) + HOOK.bar_radius, abs=3e-3)


def _along_bar(hook, fraction):
    """The point at ``fraction`` of the bar's arc length from the post (whole polyline)."""
    pl = hook.bar_polyline()
    seg = np.linalg.norm(np.diff(pl, axis=0), axis=1)
    target = fraction * seg.sum()
    k = min(int(np.searchsorted(np.cumsum(seg), target)), len(seg) - 1)
    t = (target - (np.cumsum(seg)[k] - seg[k])) / seg[k]
    return pl[k] + t * (pl[k + 1] - pl[k])


@pytest.mark.slow
def test_hang_is_deterministic_and_batched_equals_single():
    rng = np.random.default_rng(3)
    mugs = [S.sample_mug(rng) for _ in range(2)]
    hooks = [S.sample_hook(rng, family=f) for f in ("angled", "curved")]
    poses = []
    for m, h in zip(mugs, hooks):
        point = _along_bar(h, 0.6)
        poses.append(_threaded_pose(m, point))
        poses.append(_threaded_pose(m, point + np.array([0.0, 0.09, 0.0])))
    poses = np.array(poses)
    ml = [mugs[0], mugs[0], mugs[1], mugs[1]]
    hl = [hooks[0], hooks[0], hooks[1], hooks[1]]
    a = sim.hang_tests(ml, hl, poses)
    b = sim.hang_tests(ml, hl, poses)
    np.testing.assert_array_equal(a.final_pose, b.final_pose)
    np.testing.assert_array_equal(a.start_collision_free, [True, True, True, True])
    np.testing.assert_array_equal(a.success, [True, False, True, False])  # threaded holds, beside falls
    for i in range(4):
        single = sim.hang_tests(ml[i], hl[i], poses[i : i + 1])
        assert single.success[0] == a.success[i]
        np.testing.assert_allclose(single.final_pose[0], a.final_pose[i], atol=1e-5)


def test_hang_arguments_are_checked():
    with pytest.raises(ValueError, match="mug_pose"):
        sim.hang_test(MUG, HOOK, np.zeros(6))
    with pytest.raises(ValueError, match="quaternion"):
        sim.hang_tests(MUG, HOOK, np.zeros((1, 7)))
    with pytest.raises(ValueError, match="mugs"):
        sim.hang_tests([MUG, MUG], HOOK, np.tile(np.r_[0, 0, 0.5, 0, 0, 0, 1.0], (3, 1)))
    with pytest.raises(ValueError, match="settle_time"):
        SC.HangSceneConfig(settle_time=0.0)


def test_lowest_z_of_primitives_is_exact():
    box = S.Primitive("box", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), (0.05, 0.03, 0.02))
    cap = S.capsule_between((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.01)
    s = math.sin(math.pi / 4)
    poses = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],  # upright
                      [0.0, 0.0, 1.0, s, 0.0, 0.0, s]])  # 90 deg about x: the y half extent points down
    np.testing.assert_allclose(SC.lowest_z([box], poses), [1.0 - 0.02, 1.0 - 0.03], atol=1e-12)
    # capsule along x from the origin: rotating 90 deg about y sends its far end to z = -0.1
    q = np.array([0.0, s, 0.0, s])
    np.testing.assert_allclose(SC.lowest_z([cap], np.r_[0.0, 0.0, 1.0, q][None]), [1.0 - 0.1 - 0.01], atol=1e-12)
    # a mug standing on its bottom: lowest point is its bottom, body_height / 2 below the origin
    np.testing.assert_allclose(SC.lowest_z(MUG.primitives, np.r_[0.0, 0.0, 0.5, 0, 0, 0, 1.0][None]),
                               [0.5 - MUG.body_height / 2], atol=1e-12)


@pytest.mark.slow
def test_lowest_z_matches_dense_surface_samples():
    # every primitive kind under random rotations: the exact lowest point against the
    # lowest of many points sampled on the primitive's surface (a bound from above)
    import trimesh

    rng = np.random.default_rng(0)
    prims = (
        S.Primitive("box", (0.01, -0.02, 0.03, 0.0, 0.0, 0.0, 1.0), (0.05, 0.03, 0.02)),
        S.Primitive("sphere", (0.0, 0.04, 0.0, 0.0, 0.0, 0.0, 1.0), (0.015,)),
        S.capsule_between((0.0, 0.0, 0.0), (0.07, 0.02, -0.01), 0.008),
        S.Primitive("cylinder", (-0.03, 0.0, 0.01, 0.2, 0.1, 0.0, 0.9746794), (0.02, 0.04)),
        S.Primitive("convex", (0.02, 0.0, -0.01, 0.0, 0.0, 0.0, 1.0), (),
                    trimesh.creation.icosphere(1, radius=0.02).vertices * [1.0, 0.5, 1.5]),
    )
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    poses = np.concatenate([rng.normal(scale=0.1, size=(64, 3)), q], axis=1)
    for p in prims:
        exact = SC.lowest_z((p,), poses)
        if p.kind == "convex":
            pts = np.asarray(p.vertices)
        else:
            m = {"box": lambda: trimesh.creation.box(2 * np.asarray(p.params)),
                 "sphere": lambda: trimesh.creation.icosphere(4, radius=p.params[0]),
                 "capsule": lambda: trimesh.creation.capsule(2 * p.params[1], p.params[0], count=[64, 64]),
                 "cylinder": lambda: trimesh.creation.cylinder(p.params[0], 2 * p.params[1], sections=256)}[p.kind]()
            pts = np.asarray(m.vertices)
        pp = np.asarray(p.pose)
        body = np.stack([_rot(pp[3:], v) for v in pts]) + pp[:3]
        sampled = np.array([(np.stack([_rot(pose[3:], v) for v in body])[:, 2]).min() + pose[2] for pose in poses])
        assert np.all(exact <= sampled + 1e-12), p.kind
        np.testing.assert_allclose(exact, sampled, atol=2e-4, err_msg=p.kind)
    # a tuple of all of them: the minimum over the parts; NaN for a zero quaternion
    both = SC.lowest_z(prims, poses)
    np.testing.assert_allclose(both, np.min([SC.lowest_z((p,), poses) for p in prims], axis=0), atol=1e-15)
    assert np.isnan(SC.lowest_z(prims, np.zeros((1, 7))))[0]


@pytest.mark.slow
def test_hang_contact_buffer_grows_instead_of_dropping_contacts(monkeypatch):
    # one contact slot per world: every collide overflows at first, the buffer grows,
    # and the drops end exactly as with the default buffer
    bar = np.array([0.1, 0.0, 0.30])
    poses = np.stack([_threaded_pose(MUG, bar), _threaded_pose(MUG, bar) + np.r_[0.0, 0.12, 0.0, 0, 0, 0, 0],
                      np.r_[bar - _rot(Q_ACROSS, np.array([MUG.body_radius - 0.0025, 0.0, 0.0])), Q_ACROSS]])
    one_batch = SC.HangSceneConfig(screen_time=0)  # one collider for the whole run
    ref = sim.hang_tests(MUG, HOOK, poses, config=one_batch)
    grown = []
    real = SC._Collider._build

    def build(self, capacity):
        real(self, capacity)
        grown.append(self.capacity)

    monkeypatch.setattr(SC, "_HANG_CONTACTS_PER_WORLD", 1)
    monkeypatch.setattr(SC, "_HANG_CONTACTS_MIN", 0)
    monkeypatch.setattr(SC._Collider, "_build", build)
    small = sim.hang_tests(MUG, HOOK, poses, config=one_batch)
    assert grown[0] == 3 and len(grown) > 1 and grown == sorted(grown)
    np.testing.assert_array_equal(small.success, ref.success)
    np.testing.assert_array_equal(small.start_collision_free, ref.start_collision_free)
    np.testing.assert_array_equal(small.final_pose, ref.final_pose)


def test_collider_treats_a_full_contact_buffer_as_overflow():
    # Newton stops counting at the capacity on some paths, so a buffer that ends up
    # exactly full may have dropped contacts: 9 slots grow to 36, which these resting
    # boxes and capsules fill exactly (36 of their 48 contacts), and must grow again
    import newton
    import warp as wp

    with wp.ScopedDevice("cpu"):
        b = newton.ModelBuilder()
        for i in range(6):
            body = b.add_body(xform=wp.transform((0.3 * i, 0.0, 0.045), wp.quat_identity()))
            b.add_shape_box(body, hx=0.05, hy=0.05, hz=0.05)
            body = b.add_body(xform=wp.transform((0.3 * i, 0.5, 0.015), wp.quat_identity()))
            b.add_shape_capsule(body, radius=0.02, half_height=0.05)
        b.add_ground_plane()
        model = b.finalize(device="cpu")
        state = model.state()
        true_count = int(SC._Collider(model, None).collide(state).rigid_contact_count.numpy()[0])
        pipe = newton.CollisionPipeline(model, rigid_contact_max=36)
        c = pipe.contacts()
        pipe.collide(state, c)
        assert int(c.rigid_contact_count.numpy()[0]) == 36 < true_count  # truncated, not over-counted
        col = SC._Collider(model, 9)
        got = col.collide(state)
        assert int(got.rigid_contact_count.numpy()[0]) == true_count and col.capacity > true_count


def test_push_episode_takes_friction_and_dt_from_config():
    """push_episode's dt / friction default to the config's, so a config alone changes the physics."""
    # a fast push (0.6 m/s for 0.2 s), then the pusher stops and the box slides on
    x = np.r_[np.linspace(-0.06, 0.0, 2), np.zeros(10)]
    path = np.stack([x, np.zeros(12)], axis=1)
    slippery = sim.push_episode(BOX, 0.02, path, pusher_xy0=(-0.12, 0.0), config=SC.PushSceneConfig(friction=0.05))
    grippy = sim.push_episode(BOX, 0.02, path, pusher_xy0=(-0.12, 0.0), config=SC.PushSceneConfig(friction=0.9))
    explicit = sim.push_episode(BOX, 0.02, path, pusher_xy0=(-0.12, 0.0), friction=0.9,
                                config=SC.PushSceneConfig(friction=0.05))
    # sliding distance ~ v^2 / (2 mu g): far longer on the slippery table
    assert slippery[-1, 0] > grippy[-1, 0] + 0.02
    np.testing.assert_allclose(explicit, grippy, atol=1e-9)  # an explicit argument overrides the config


def test_trimesh_mug_collision_model_keeps_the_handle_hole():
    """A plain (non-convex) trimesh mug decomposes into boxes quickly (winding-number inside
    test) and the handle's hole stays open while the wall and handle are covered."""
    import time

    mug = S.sample_mug(1)
    t0 = time.perf_counter()
    prims = SC.collision_model(mug.mesh(), voxel_pitch=0.004)
    assert time.perf_counter() - t0 < 60.0  # trimesh's contains() took minutes here
    boxes = [p for p in prims if p.kind == "box"]
    assert len(boxes) == len(prims) > 10

    def covered(point):
        return any(np.all(np.abs(point - np.asarray(p.pose[:3])) <= np.asarray(p.params)) for p in boxes)

    # the hole: halfway between the body's outer wall and the handle's tube, at the handle's height
    tube_inner = mug.handle_center[0] + mug.handle_arc_radius - mug.handle_tube_radius
    hole = np.array([0.5 * (mug.body_radius + tube_inner), 0.0, mug.handle_center[2]])
    assert not covered(hole)
    wall = np.array([mug.body_radius - 0.5 * mug.wall_thickness, 0.0, 0.0])
    handle = np.asarray(mug.handle_points()[len(mug.handle_points()) // 2])
    assert covered(wall) and covered(handle)
    assert SC.collision_model(mug.mesh(), voxel_pitch=0.004) is prims  # cached per mesh content
