"""Task settings and the hang frame rule: the mug rendered from its stored SDF equals the mesh posed directly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf.sim import shapes, tasks


def _rotation(pose):
    x, y, z, w = pose[3:] / np.linalg.norm(pose[3:])
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _scene(shape=(24, 24, 24), half=0.1, seed=5):
    mug = shapes.sample_mug(seed)
    c = np.array([0.12, -0.03, 0.31])  # some scene grid centre, as for a hook's pose region
    lo, hi = c - half, c + half
    grid = ws.Grid(tuple(lo), tuple(hi), shape)
    sdf_mug = mug.sdf(tasks.mug_body_grid(lo, hi, shape))  # as datagen stores it
    return mug, grid, lo, hi, c, sdf_mug


def _posed_mesh(mug, pose):
    m = mug.mesh().copy()
    R = _rotation(pose)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pose[:3]
    m.apply_transform(T)
    return m, R


def test_mug_grid_pose_is_exact_for_lattice_poses():
    """A 90-degree turn about z and a shift by whole cells map nodes onto nodes: no interpolation error."""
    mug, grid, lo, hi, c, sdf_mug = _scene()
    h = grid.spacing[0]
    s = math.sqrt(0.5)
    pose = np.array([*(c + h * np.array([2.0, -1.0, 1.0])), 0.0, 0.0, s, s])
    rendered = ws.transform(sdf_mug, grid, torch.as_tensor(tasks.mug_grid_pose(pose, lo, hi), dtype=torch.float32))
    mesh, R = _posed_mesh(mug, pose)
    direct = ws.sdf_mesh(grid, mesh)
    # compare where the body-frame point of the node lies inside the stored grid (no extension)
    x = grid.points(dtype=torch.float64).numpy()
    body = (x - pose[:3]) @ R + c
    inside = np.all((body >= lo - 1e-9) & (body <= hi + 1e-9), axis=-1)
    assert inside.mean() > 0.7
    np.testing.assert_allclose(rendered.numpy()[inside], direct.numpy()[inside], atol=2e-6)
    # the naive rule (the world pose used as is) renders the mug elsewhere
    wrong = ws.transform(sdf_mug, grid, torch.as_tensor(pose, dtype=torch.float32))
    assert np.abs(wrong.numpy() - direct.numpy())[inside].max() > 0.05


def test_mug_grid_pose_general_pose_matches_mesh_within_interpolation_error():
    mug, grid, lo, hi, c, sdf_mug = _scene(shape=(40, 40, 40), half=0.09)
    rng = np.random.default_rng(0)
    q = rng.standard_normal(4)
    pose = np.array([*(c + rng.uniform(-0.005, 0.005, 3)), *(q / np.linalg.norm(q))])
    rendered = ws.transform(sdf_mug, grid, torch.as_tensor(tasks.mug_grid_pose(pose, lo, hi), dtype=torch.float32))
    direct = ws.sdf_mesh(grid, _posed_mesh(mug, pose)[0]).numpy()
    err = np.abs(rendered.numpy() - direct)
    h = grid.spacing[0]
    near = np.abs(direct) < 0.03  # within the grid on both sides (far nodes use the extension)
    assert np.median(err[near]) < 0.05 * h and np.percentile(err[near], 99) < 0.5 * h


def test_centred_pose_renders_a_batch_of_scenes_on_one_grid():
    rng = np.random.default_rng(1)
    mug = shapes.sample_mug(2)
    shape = (16, 16, 16)
    half = 0.09
    centres = np.array([[0.1, 0.0, 0.3], [0.05, 0.02, 0.27]])
    lo, hi = centres - half, centres + half
    q = rng.standard_normal((2, 4))
    poses = np.concatenate([centres + rng.uniform(-0.01, 0.01, (2, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)], 1)
    body = tasks.mug_body_grid(lo[0], hi[0], shape)
    sdf = mug.sdf(body)
    batch = ws.transform(sdf, body, torch.as_tensor(tasks.mug_centred_pose(poses, lo, hi), dtype=torch.float32))
    for i in range(2):
        grid = ws.Grid(tuple(lo[i]), tuple(hi[i]), shape)
        one = ws.transform(sdf, grid, torch.as_tensor(tasks.mug_grid_pose(poses[i], lo[i], hi[i]), dtype=torch.float32))
        torch.testing.assert_close(batch[i], one, atol=2e-6, rtol=0)


def test_frame_helpers_numpy_torch_and_gradient():
    rng = np.random.default_rng(2)
    pose = rng.standard_normal((3, 7))
    lo, hi = rng.standard_normal((3, 3)), rng.standard_normal((3, 3))
    for fn in (tasks.mug_grid_pose, tasks.mug_centred_pose):
        a = fn(pose, lo, hi)
        b = fn(torch.tensor(pose), torch.tensor(lo), torch.tensor(hi))
        np.testing.assert_allclose(b.numpy(), a, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(a[:, 3:], pose[:, 3:])
        t = torch.tensor(pose, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: fn(p, torch.tensor(lo), torch.tensor(hi)), (t,))
    # r - R c against an explicit rotation matrix (unit quaternion after normalising)
    R = np.stack([_rotation(p) for p in pose])
    c = 0.5 * (lo + hi)
    np.testing.assert_allclose(tasks.mug_grid_pose(pose, lo, hi)[:, :3], pose[:, :3] - np.einsum("nij,nj->ni", R, c),
                               atol=1e-12)
    with pytest.raises(ValueError, match="mug_pose"):
        tasks.mug_grid_pose(np.zeros(6), lo[0], hi[0])



def test_task_objects_are_shared_by_datagen_datasets_and_checks(tmp_path):
    import dataclasses
    import json

    from warp_sdf.sim import check, datagen, storage

    push = datagen.push_config("small")
    assert isinstance(push, tasks.PushTask) and push.task() == tasks.PushTask(grid_shape=(48, 48))
    assert push.scene_config().dt == push.dt and push.scene_config().friction == push.friction
    assert push.step_length == pytest.approx(push.pusher_speed * push.dt)
    hang = datagen.hang_config("paper")
    assert hang.task() == tasks.HangTask()
    assert hang.scene_config().settle_time == hang.settle_time
    # a dataset's config holds the task's fields: Dataset.task reads them back
    w = storage.DatasetWriter(tmp_path / "p", "push", dataclasses.replace(push, dt=0.2), 0, planned_shards=1)
    w.record(w.write_shard_file(0, "train", 0, {"a": np.zeros(1)}))
    w.finish()
    assert storage.open_dataset(tmp_path / "p").task == tasks.PushTask(grid_shape=(48, 48), dt=0.2)
    assert datagen._config_from_dict("push", storage.open_dataset(tmp_path / "p").config) == dataclasses.replace(
        push, dt=0.2)
    # a plan file may carry the task; "dt" is short for task_config.dt
    plan = {"task": "push", "shape": {"seed": 1}, "pusher_radius": 0.02, "object_pose0": [0, 0, 0],
            "goal": {"center": [0.2, 0.0]}, "pusher_xy": [[-0.1, 0.0]], "task_config": {"friction": 0.3}, "dt": 0.2}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    assert check.load_plan(tmp_path / "plan.json")["task_config"] == tasks.PushTask(friction=0.3, dt=0.2)
    plan["task_config"]["dt"] = 0.1
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    with pytest.raises(ValueError, match="differ"):
        check.load_plan(tmp_path / "plan.json")
    with pytest.raises(ValueError, match="2D"):
        tasks.PushTask(grid_shape=(4, 4, 4))
    with pytest.raises(ValueError, match="dt"):
        tasks.PushTask(dt=0.0)


def test_configs_stored_before_a_rule_read_back_with_the_rule_then():
    import dataclasses

    from warp_sdf.sim import datagen, storage

    old_hang = {k: v for k, v in storage.json_safe(datagen.hang_config("paper")).items()
                if k not in ("settle_time", "rest_speed", "rest_angular_speed", "rest_time")}
    task = tasks.task_from_config("hang", old_hang)
    assert task.rest_speed == 0.0 and task.settle_time == 1.0  # the 1 s rule, no rest test
    assert not task.scene_config().rest_test
    assert datagen._config_from_dict("hang", old_hang).task() == task
    new_hang = storage.json_safe(datagen.hang_config("paper"))
    assert tasks.task_from_config("hang", new_hang) == tasks.HangTask()
    assert datagen._config_from_dict("hang", new_hang) == datagen.hang_config("paper")
    old_push = {k: v for k, v in storage.json_safe(datagen.push_config("paper")).items() if k != "stop_at_grid_edge"}
    assert datagen._config_from_dict("push", old_push) == dataclasses.replace(datagen.push_config("paper"),
                                                                               stop_at_grid_edge=False)
