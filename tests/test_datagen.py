"""Dataset generation: small configs of the real code paths (Newton, kernel core SDFs, storage).

Determinism across worker counts and Ray, resume after an interruption, stored values
checked against an independent recomputation.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

import warp_sdf as ws
from warp_sdf.sim import datagen, storage
from warp_sdf.sim.geometry import footprints_inside_box

PUSH = datagen.PushDatagenConfig(name="test", splits={"train": 4}, scenes_per_shard=2, grid_shape=(40, 40),
                                 push_steps=5, max_pushes=2)
HANG = datagen.HangDatagenConfig(name="test", splits={"train": 2, "test": 1}, scenes_per_shard=2, poses_per_scene=4,
                                 max_drops=8, max_redraws=1, round_drops=8, grid_shape=(14, 14, 14))


def _arrays(root):
    ds = storage.open_dataset(root, verify="eager")
    return {info.name: ds.load_shard(info) for info in ds.shards}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].keys() == b[name].keys(), name
        for k in a[name]:
            np.testing.assert_array_equal(a[name][k], b[name][k], err_msg=f"{name}:{k}")


@pytest.fixture(scope="module")
def push_ref(tmp_path_factory):
    root = tmp_path_factory.mktemp("push") / "ref"
    res = datagen.generate("push", PUSH, 7, root, workers=1, progress=False)
    assert res["complete"] and res["done"] == 2
    return root


def test_push_values(push_ref):
    from warp_sdf import sim

    ds = storage.open_dataset(push_ref)
    assert len(ds) == 4 and ds.kind == "push" and ds.config["grid_shape"] == [40, 40]
    grid = ws.Grid(PUSH.grid_lo, PUSH.grid_hi, PUSH.grid_shape)
    tasks = datagen.plan_shards(PUSH)
    scenes = list(ds.scenes())
    for scene in scenes:
        info = next(s for s in ds.shards if s.name == scene["shard"])
        rng = datagen._scene_rngs(7, tasks[info.index])[scene["index"] - info.first_scene]
        shape = sim.sample_push_shape(rng)
        radius = sim.sample_pusher_radius(rng)
        assert scene["shape.kind"] == shape.kind
        assert scene["pusher_radius"] == np.float32(radius)
        np.testing.assert_allclose(scene["sdf_object"], shape.sdf(grid).numpy(), atol=0)
        # the pusher's disc: |x| - r, exactly representable up to float32 rounding
        pts = grid.points(dtype=__import__("torch").float64).numpy()
        np.testing.assert_allclose(scene["sdf_pusher"], np.linalg.norm(pts, axis=-1) - radius, atol=2e-6)
        np.testing.assert_array_equal(scene["footprint"][: scene["footprint_count"]], shape.footprint.astype(np.float32))
        # the episode starts at rest at the sampled pose; every push has a start row without contact
        np.testing.assert_array_equal(scene["object_pose"][0], scene["object_pose0"])
        k = scene["push_index"]
        assert k[0] == 0 and np.all(np.diff(k) >= 0) and k.max() + 1 == scene["push_count"]
        firsts = np.flatnonzero(np.diff(np.concatenate([[-1], k])))
        assert not scene["contact"][firsts].any()
        # every push has its start row, push_steps moving and rest_steps still rows; only the last
        # may be cut short, where the object would have left X_h (the episode ends there)
        per_push = np.bincount(k, minlength=int(scene["push_count"]))
        full = PUSH.push_steps + PUSH.rest_steps + 1
        assert np.all(per_push[:-1] == full) and 1 <= per_push[-1] <= full
        assert (per_push[-1] < full) <= bool(scene["left_grid"])
        # every stored row has the object wholly inside X_h
        assert np.all(footprints_inside_box(scene["object_pose"], np.repeat(scene["footprint"][None], len(k), 0),
                                            np.full(len(k), scene["footprint_count"]), PUSH.grid_lo, PUSH.grid_hi))
        # pusher moves pusher_speed * dt per moving step, in a straight line
        seg = scene["pusher_xy"][firsts[0]: firsts[0] + min(PUSH.push_steps + 1, per_push[0])]
        np.testing.assert_allclose(np.linalg.norm(np.diff(seg, axis=0), axis=1), PUSH.pusher_speed * PUSH.dt, atol=1e-6)
        assert PUSH.pusher_speed * PUSH.dt == pytest.approx(0.021)  # the paper-matched step (docs/datasets.md)
        final_off = np.any(np.abs(scene["object_pose"][-1, :2]) > PUSH.table_half_extent)
        assert bool(scene["left_table"]) == bool(final_off)
    # pushes aimed at the object do touch it and move it
    contact = ds.array("step.contact")
    assert 0.2 < contact.mean() < 0.95
    # per push: touched -> the object moved along the push direction; untouched -> it stayed (creep bound)
    moved = []
    for s in scenes:
        for k in np.unique(s["push_index"]):
            rows = s["push_index"] == k
            d = s["object_pose"][rows][-1, :2] - s["object_pose"][rows][0, :2]
            u = s["pusher_xy"][rows][-1] - s["pusher_xy"][rows][0]
            if s["contact"][rows].any():
                assert np.dot(d, u / np.linalg.norm(u)) > 0
                moved.append(np.linalg.norm(d))
            else:
                assert np.linalg.norm(d) < 1e-3
    assert moved and max(moved) > 0.01


def test_push_ends_where_the_object_would_leave_the_grid():
    cfg = dataclasses.replace(PUSH, splits={"train": 3}, scenes_per_shard=3, grid_lo=(-0.16, -0.16),
                              grid_hi=(0.16, 0.16), grid_shape=(16, 16), max_pushes=6, start_half_extent=0.06)
    data = datagen.generate_push_shard(cfg, 3, datagen.plan_shards(cfg)[0])
    sc, st, off = data["scene"], data["step"], data["step_offsets"]
    assert sc["left_grid"].sum() >= 2  # pushes of 0.1 m from |x|, |y| <= 0.06 reach the edge of a 0.32 m grid
    for i in range(3):
        rows = slice(off[i], off[i + 1])
        n = off[i + 1] - off[i]
        inside = footprints_inside_box(st["object_pose"][rows], np.repeat(sc["footprint"][i][None], n, 0),
                                       np.full(n, sc["footprint_count"][i]), cfg.grid_lo, cfg.grid_hi)
        assert inside.all()
        k = st["push_index"][rows]
        assert k.max() + 1 == sc["push_count"][i]
        if sc["left_grid"][i]:
            # the episode stopped in its last push, and its last stored pose is near the edge
            assert sc["push_count"][i] <= cfg.max_pushes
            q = st["object_pose"][rows][-1]
            assert np.max(np.abs(q[:2])) + float(np.linalg.norm(sc["footprint"][i][: sc["footprint_count"][i]],
                                                                  axis=1).max()) > 0.16 - 0.03
    # without the rule the same episodes run on past the edge
    loose = datagen.generate_push_shard(dataclasses.replace(cfg, stop_at_grid_edge=False), 3,
                                        datagen.plan_shards(cfg)[0])
    assert "left_grid" not in loose["scene"] and len(loose["step"]["contact"]) > len(st["contact"])
    with pytest.raises(ValueError, match="start_half_extent"):
        datagen.generate_push_shard(dataclasses.replace(cfg, start_half_extent=0.15), 3, datagen.plan_shards(cfg)[0])


def test_push_first_push_matches_single_episode(push_ref):
    """The first push of a stored episode, replayed alone with push_episode, gives the same poses."""
    from warp_sdf import sim

    ds = storage.open_dataset(push_ref)
    scene = next(iter(ds.scenes()))
    tasks = datagen.plan_shards(PUSH)
    rng = datagen._scene_rngs(7, tasks[0])[0]
    shape, radius = sim.sample_push_shape(rng), sim.sample_pusher_radius(rng)
    rows = scene["push_index"] == 0
    path = scene["pusher_xy"][rows].astype(np.float64)
    poses, contact = sim.push_episode(shape, radius, path[1:], object_pose0=scene["object_pose0"].astype(np.float64),
                                      dt=PUSH.dt, pusher_xy0=path[0], return_contact=True)
    np.testing.assert_allclose(poses, scene["object_pose"][rows][1:], atol=2e-4)
    assert np.mean(contact == scene["contact"][rows][1:]) >= 0.9


@pytest.mark.slow
def test_push_determinism_across_workers(push_ref, tmp_path):
    datagen.generate("push", PUSH, 7, tmp_path / "w2", workers=2, progress=False)
    _assert_same(_arrays(push_ref), _arrays(tmp_path / "w2"))
    # another seed gives other data
    datagen.generate("push", dataclasses.replace(PUSH, splits={"train": 2}), 8, tmp_path / "s8", progress=False)
    other = _arrays(tmp_path / "s8")["shard-00000.npz"]
    assert not np.array_equal(other["scene.object_pose0"], _arrays(push_ref)["shard-00000.npz"]["scene.object_pose0"])


def test_push_resume_after_interruption(push_ref, tmp_path):
    root = tmp_path / "resume"
    with pytest.raises(datagen._TestInterrupt):
        datagen.generate("push", PUSH, 7, root, workers=1, progress=False, fail_after=1)
    # a killed writer may also leave a temporary behind: never listed, cleaned up on resume
    (root / "shards" / ".tmp-shard-00001.npz.killed").write_bytes(b"PK\x03\x04partial")
    with pytest.raises(storage.DatasetError, match="incomplete.*1 of 2"):
        storage.open_dataset(root)
    manifest = json.loads((root / "manifest.json").read_text())
    assert list(manifest["shards"]) == ["shard-00000.npz"]
    res = datagen.generate("push", PUSH, 7, root, workers=1, progress=False)
    assert res["done"] == 1 and res["complete"]
    assert not (root / "shards" / ".tmp-shard-00001.npz.killed").exists()
    _assert_same(_arrays(push_ref), _arrays(root))
    # nothing left to do: a third call writes nothing
    assert datagen.generate("push", PUSH, 7, root, progress=False)["done"] == 0
    # a different seed in the same directory is refused
    with pytest.raises(storage.DatasetError, match="different kind, config or seed"):
        datagen.generate("push", PUSH, 8, root, progress=False)


@pytest.mark.slow
def test_push_ray_matches(push_ref, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is an optional extra (pip install 'warp-sdf[ray]')")
    # Ray >= 2.5x removed local_mode (ray.init(local_mode=True) raises); a local
    # single-node instance runs the very same task code path.
    datagen.generate("push", PUSH, 7, tmp_path / "ray", workers=2, use_ray=True, progress=False,
                     ray_init={"num_cpus": 2})
    assert not ray.is_initialized()
    _assert_same(_arrays(push_ref), _arrays(tmp_path / "ray"))


@pytest.mark.slow
def test_hang_values(tmp_path):
    from warp_sdf import sim

    res = datagen.generate("hang", HANG, 3, tmp_path / "hang", workers=1, progress=False)
    assert res["complete"]
    ds = storage.open_dataset(tmp_path / "hang")
    assert ds.splits == ["train", "test"] and ds.scene_count("train") == 2 and ds.scene_count("test") == 1
    tasks = datagen.plan_shards(HANG)
    for scene in ds.scenes():
        info = next(s for s in ds.shards if s.name == scene["shard"])
        # the stored pair: the scene's own stream, or its redraw-th fresh draw
        rng = datagen.hang_pair_rng(3, tasks[info.index], scene["index"] - info.first_scene, int(scene["redraws"]))
        mug, hook = sim.sample_mug(rng), sim.sample_hook(rng)
        assert scene["mug.body_radius"] == pytest.approx(mug.body_radius, rel=1e-12)
        assert scene["hook.family"] == hook.family
        q = scene["mug_pose"].astype(np.float64)
        assert q.shape == (HANG.poses_per_scene, 7)
        np.testing.assert_allclose(np.linalg.norm(q[:, 3:], axis=1), 1.0, atol=1e-6)
        region = hook.pose_region()
        assert np.all(q[:, :3] >= region[0] - 1e-6) and np.all(q[:, :3] <= region[1] + 1e-6)
        # labels: success needs a collision-free start; found_success summarises them
        assert not np.any(scene["success"] & ~scene["collision_free"])
        assert bool(scene["found_success"]) == bool(scene["success"].any())
        # search bookkeeping: drops of the stored pair in whole chunks, within the budget;
        # a scene without a success used every drop of every pair
        p = HANG.poses_per_scene
        assert scene["drops"] % p == 0 and p <= scene["drops"] <= HANG.max_drops
        assert 0 <= scene["redraws"] <= HANG.max_redraws
        assert scene["drops"] <= scene["total_drops"] <= (HANG.max_redraws + 1) * HANG.max_drops
        assert scene["total_drops"] == scene["redraws"] * HANG.max_drops + scene["drops"]
        if not scene["found_success"]:
            assert scene["redraws"] == HANG.max_redraws and scene["drops"] == HANG.max_drops
        else:
            # the stored chunk is the first one with a success: its last success is in it
            assert scene["success"].any()
        # relabelling the stored poses in Newton (the task's drop physics) reproduces the stored labels
        res = sim.hang_tests([mug] * len(q), [hook] * len(q), q, config=HANG.scene_config())
        np.testing.assert_array_equal(res.start_collision_free, scene["collision_free"])
        np.testing.assert_array_equal(res.success, scene["success"])
        np.testing.assert_array_equal(res.by_handle, scene["by_handle"])
        assert not np.any(scene["by_handle"] & ~scene["success"])
        np.testing.assert_allclose(scene["decided_at"], res.time, atol=1e-6)
        assert np.all((scene["decided_at"] >= 0) & (scene["decided_at"] <= HANG.settle_time + 1e-6))
        # SDFs: hook in world coordinates on X, mug in its own frame on X shifted to its centre
        grid = ws.Grid(scene["grid_lo"].astype(np.float64), scene["grid_hi"].astype(np.float64), HANG.grid_shape)
        c = 0.5 * (np.asarray(grid.lo) + np.asarray(grid.hi))
        np.testing.assert_allclose(c, region.mean(axis=0), atol=1e-6)
        np.testing.assert_allclose(scene["sdf_hook"], hook.sdf(grid).numpy(), atol=1e-6)
        body = ws.Grid(tuple(np.asarray(grid.lo) - c), tuple(np.asarray(grid.hi) - c), grid.shape)
        np.testing.assert_allclose(scene["sdf_mug"], mug.sdf(body).numpy(), atol=1e-6)
        # some node lies within half a cell diagonal of the mug's surface; the far corner is far
        h = max(grid.spacing)
        assert np.abs(scene["sdf_mug"]).min() <= 0.5 * math.sqrt(3) * h and scene["sdf_mug"][0, 0, 0] > 0.1
    # the --rerun recording of a hang dataset: the labelled poses and labels of the first scene
    from warp_sdf import viz

    datagen.record_dataset(tmp_path / "hang", tmp_path / "hang.rrd", scene_count=1)
    data = viz.read_recording(tmp_path / "hang.rrd")
    first = next(iter(ds.scenes()))
    tr = data["/hang/train/scene_00000/world/mug"]
    got = np.array([tr["Transform3D:translation"][k][0] for k in np.argsort(tr["step"])])
    np.testing.assert_allclose(got, first["mug_pose"][:, :3], atol=1e-6)
    sc = data["/hang/train/scene_00000/plots/success"]
    np.testing.assert_array_equal([sc["Scalars:scalars"][k][0] for k in np.argsort(sc["step"])],
                                  first["success"].astype(float))
    assert "/hang/train/scene_00000/world/hook/mesh" in data


def test_hang_search_budget_is_checked():
    task = datagen.plan_shards(HANG)[0]
    with pytest.raises(ValueError, match="multiple of poses_per_scene"):
        datagen.generate_hang_shard(dataclasses.replace(HANG, max_drops=10), 0, task)
    with pytest.raises(ValueError, match="max_drops and round_drops"):
        datagen.generate_hang_shard(dataclasses.replace(HANG, round_drops=2), 0, task)
    with pytest.raises(ValueError, match="max_redraws"):
        datagen.generate_hang_shard(dataclasses.replace(HANG, max_redraws=-1), 0, task)


def test_shard_plan_and_rngs():
    paper = datagen.push_config("paper")
    tasks = datagen.plan_shards(paper)
    assert sum(t.scene_count for t in tasks) == 14975
    hang = datagen.plan_shards(datagen.hang_config("paper"))
    counts = {}
    for t in hang:
        counts[t.split] = counts.get(t.split, 0) + t.scene_count
    assert counts == {"train": 1600, "test": 400, "eval": 150}
    assert datagen.hang_config("paper").poses_per_scene == 20
    # seeds depend on (seed, shard index, scene) only
    a = datagen._scene_rngs(5, tasks[3])[1].random(4)
    b = datagen._scene_rngs(5, datagen.ShardTask(3, "x", 0, 2))[1].random(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, datagen._scene_rngs(5, tasks[2])[1].random(4))
    with pytest.raises(ValueError, match="config"):
        datagen.push_config("huge")
    with pytest.raises(ValueError, match="workers"):
        datagen.generate("push", PUSH, 0, "/tmp/never", workers=0)
    with pytest.raises(ValueError, match="kind"):
        datagen.generate("slide", PUSH, 0, "/tmp/never")


def test_transfer_path_keeps_clear():
    rng = np.random.default_rng(0)
    for _ in range(50):
        c = rng.uniform(-0.2, 0.2, 2)
        clearance = rng.uniform(0.05, 0.1)
        a0, a1 = rng.uniform(-math.pi, math.pi, 2)
        p0 = c + rng.uniform(0.03, clearance) * np.array([math.cos(a0), math.sin(a0)])
        p1 = c + rng.uniform(0.03, clearance) * np.array([math.cos(a1), math.sin(a1)])
        path = datagen._transfer_path(p0, p1, c, clearance, 0.01)
        np.testing.assert_array_equal(path[-1], p1)
        steps = np.linalg.norm(np.diff(np.vstack([p0, path]), axis=0), axis=1)
        assert steps.max() <= 0.01 + 1e-12
        # the distance to the centre never drops below min(start, end) distances
        d = np.linalg.norm(path - c, axis=1)
        assert d.min() >= min(np.linalg.norm(p0 - c), np.linalg.norm(p1 - c)) - 1e-12


def test_cli_small_push_with_recording(tmp_path):
    """`warp-sdf datagen push --config small ... --rerun`: the CLI path, and the recording shows the stored data."""
    from warp_sdf import cli, viz

    out = tmp_path / "push_small"
    assert cli.main(["datagen", "push", "--config", "small", "--seed", "2", "--out", str(out), "--no-progress",
                     "--rerun", str(tmp_path / "d.rrd"), "--rerun-scenes", "1"]) == 0
    ds = storage.open_dataset(out, verify="eager")
    assert len(ds) == sum(datagen.push_config("small").splits.values())
    assert ds.manifest["summary"]["scenes"] == len(ds)
    assert ds.manifest["summary"]["steps"] == len(ds.array("step.contact"))
    scene = next(iter(ds.scenes()))
    data = viz.read_recording(tmp_path / "d.rrd")
    p = "/push/train/scene_00000"
    tr = data[f"{p}/world/object"]
    got = np.array([tr["Transform3D:translation"][k][0] for k in np.argsort(tr["step"])])
    np.testing.assert_allclose(got[:, :2], scene["object_pose"][:, :2], atol=1e-6)
    c = data[f"{p}/contact"]
    np.testing.assert_array_equal([c["Scalars:scalars"][k][0] for k in np.argsort(c["step"])],
                                  scene["contact"].astype(float))
    assert f"{p}/sdf/object" in data and f"{p}/world/object/mesh" in data
    assert json.loads(data["/config"]["TextDocument:text"][0][0])["name"] == "small"


def test_scenes_flag_overrides_the_preset_counts(tmp_path):
    from warp_sdf import cli
    from warp_sdf.errors import UsageError

    out = tmp_path / "push3"
    assert cli.main(["datagen", "push", "--config", "small", "--scenes", "3", "--out", str(out), "--no-progress"]) == 0
    ds = storage.open_dataset(out)
    assert len(ds) == 3 and ds.config["splits"] == {"train": 3} and ds.config["name"] == "small"
    assert [s.scene_count for s in ds.shards] == [2, 1]
    # the same scenes as the preset's first three (shard streams depend on (seed, shard) only)
    ref = datagen.generate_push_shard(datagen.push_config("small"), 0, datagen.plan_shards(datagen.push_config("small"))[1])
    np.testing.assert_array_equal(ds.load_shard(1)["scene.object_pose0"], ref["scene"]["object_pose0"][:1])
    paper = datagen.hang_config("paper").splits
    assert datagen.parse_scenes("hang", "eval=500", paper) == {"eval": 500}
    assert datagen.parse_scenes("hang", "test=7, train=20", paper) == {"train": 20, "test": 7}
    assert datagen.parse_scenes("push", "train=9", {"train": 14975}) == {"train": 9}
    for bad, msg in [("val=3", "SPLIT=N"), ("eval=x", "whole number"), ("eval=-1", ">= 0"), ("eval=0", "at least one"),
                     ("eval=1,eval=2", "twice")]:
        with pytest.raises(UsageError, match=msg):
            datagen.parse_scenes("hang", bad, paper)
    assert cli.main(["datagen", "hang", "--config", "small", "--scenes", "val=3", "--out", str(tmp_path / "h")]) == 2


@pytest.mark.slow
def test_sigterm_stops_the_workers_and_keeps_finished_shards(tmp_path):
    """SIGTERM to a multi-worker datagen: exit 130 as for Ctrl-C, no orphaned worker, resumable."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "push"
    cmd = [sys.executable, "-m", "warp_sdf.cli", "datagen", "push", "--config", "small", "--scenes", "60",
           "--seed", "0", "--out", str(out), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 240 and not list(out.glob("shards/shard-*.npz")):
        time.sleep(0.2)
    assert proc.poll() is None, "the job ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()[-2000:]
    left = ""
    for _ in range(50):  # the pool's workers and multiprocessing's resource tracker exit within seconds
        time.sleep(0.2)
        left = subprocess.run(["ps", "-o", "pid=,args=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
        if not left.strip():
            break
    assert not left.strip(), left  # nothing of its process group is left
    ds = storage.open_dataset(out, allow_partial=True)
    assert 0 < len(ds.shards) < 30
