"""rerun recordings: write headless .rrd files and read them back (entity paths and values)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf import viz

pytest.importorskip("rerun")


def _image(cols, k):
    fmt = cols["Image:format"][k][0]
    buf = np.asarray(cols["Image:buffer"][k][0], dtype=np.uint8)
    return buf.view(np.float32).reshape(fmt["height"], fmt["width"])


def test_render_matches_kernel_transform():
    grid = ws.Grid((-0.35, -0.35), (0.35, 0.35), (70, 60))
    phi0 = ws.sdf_box(grid, half_extents=(0.05, 0.03))
    rng = np.random.default_rng(0)
    for _ in range(3):
        pose = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi)])
        out = viz.render_sdf_2d(phi0.numpy(), grid, pose)
        ref = ws.transform(phi0, grid, torch.tensor(pose, dtype=torch.float32)).numpy()
        np.testing.assert_allclose(out, ref, atol=1e-6)
        # and with the analytic box SDF at the posed box away from edges/corners (bilinear is exact on planes)
        pts = grid.points(dtype=torch.float64).numpy()
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rel = pts - pose[:2]
        body = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
        d = np.abs(body) - np.array([0.05, 0.03])
        analytic = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
        near = np.abs(analytic) < 0.01
        assert np.median(np.abs(out[near] - analytic[near])) < 2e-3


def test_push_episode_round_trip(tmp_path):
    grid = ws.Grid((-0.35, -0.35), (0.35, 0.35), (40, 30))
    rng = np.random.default_rng(1)
    T = 5
    obj = np.cumsum(rng.uniform(-0.01, 0.02, size=(T, 3)), axis=0)
    pxy = rng.uniform(-0.2, 0.2, size=(T, 2))
    contact = np.array([False, True, True, False, True])
    scene = {"object_pose": obj, "pusher_xy": pxy, "contact": contact,
             "sdf_object": ws.sdf_box(grid, half_extents=(0.05, 0.03)).numpy(),
             "sdf_pusher": ws.sdf_sphere(grid, radius=0.02).numpy()}
    import trimesh

    box = trimesh.creation.box((0.1, 0.06, 0.05))
    path = tmp_path / "push.rrd"
    rec = viz.new_recording(path, application_id="test_push", recording_id="fixed", config={"seed": 11, "n": T})
    goal = np.array([[0.1, 0.1], [0.25, 0.1], [0.25, 0.25], [0.1, 0.25]])
    viz.record_push_episode(rec, "push/scene_0000", scene, grid=grid, object_mesh=box, pusher_radius=0.02,
                            goal_polygon=goal, extra_scalars={"coverage": np.linspace(0, 1, T)})
    rec.flush()
    del rec

    data = viz.read_recording(path)
    p = "/push/scene_0000"
    for entity in ("/config", f"{p}/world/object", f"{p}/world/object/mesh", f"{p}/world/pusher",
                   f"{p}/world/pusher/mesh", f"{p}/world/goal", f"{p}/sdf/object", f"{p}/sdf/pusher",
                   f"{p}/contact", f"{p}/plots/x", f"{p}/plots/theta", f"{p}/plots/coverage"):
        assert entity in data, f"{entity} missing; got {sorted(data)}"
    assert json.loads(data["/config"]["TextDocument:text"][0][0]) == {"seed": 11, "n": T}
    tr = data[f"{p}/world/object"]
    order = np.argsort(tr["step"])
    np.testing.assert_allclose(np.array([tr["Transform3D:translation"][k][0] for k in order])[:, :2], obj[:, :2],
                               atol=1e-6)
    quats = np.array([tr["Transform3D:quaternion"][k][0] for k in order])
    np.testing.assert_allclose(2 * np.arctan2(quats[:, 2], quats[:, 3]), obj[:, 2], atol=1e-6)
    c = data[f"{p}/contact"]
    vals = np.array([c["Scalars:scalars"][k][0] for k in np.argsort(c["step"])])
    np.testing.assert_array_equal(vals, contact.astype(float))
    cov = data[f"{p}/plots/coverage"]
    np.testing.assert_allclose([cov["Scalars:scalars"][k][0] for k in np.argsort(cov["step"])], np.linspace(0, 1, T))
    im = data[f"{p}/sdf/object"]
    k = int(np.argsort(im["step"])[3])
    expect = viz.render_sdf_2d(scene["sdf_object"], grid, obj[3]).T
    np.testing.assert_array_equal(_image(im, k), expect)
    mesh = data[f"{p}/world/object/mesh"]
    assert len(mesh["Mesh3D:vertex_positions"][0]) == len(box.vertices)


def test_hang_scene_round_trip(tmp_path):
    import trimesh

    mug = trimesh.creation.cylinder(radius=0.04, height=0.1)
    hook = trimesh.creation.box((0.02, 0.02, 0.3))
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.uniform(-0.1, 0.1, (3, 3)), rng.standard_normal((3, 4))], axis=1)
    q[:, 3:] /= np.linalg.norm(q[:, 3:], axis=1, keepdims=True)
    path = tmp_path / "hang.rrd"
    rec = viz.new_recording(path)
    viz.record_hang_scene(rec, "hang/s0", mug, hook, q, success=[True, False, False],
                          collision_free=[True, True, False], final_poses=q + np.array([0, 0, -0.1, 0, 0, 0, 0]))
    rec.flush()
    del rec
    data = viz.read_recording(path)
    for e in ("/hang/s0/world/hook/mesh", "/hang/s0/world/mug", "/hang/s0/world/mug_final", "/hang/s0/plots/success",
              "/hang/s0/plots/collision_free"):
        assert e in data
    tr = data["/hang/s0/world/mug"]
    order = np.argsort(tr["step"])
    np.testing.assert_allclose([tr["Transform3D:translation"][k][0] for k in order], q[:, :3], atol=1e-6)
    np.testing.assert_allclose([tr["Transform3D:quaternion"][k][0] for k in order], q[:, 3:], atol=1e-6)
    s = data["/hang/s0/plots/success"]
    assert [s["Scalars:scalars"][k][0] for k in np.argsort(s["step"])] == [1.0, 0.0, 0.0]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="path must end in .rrd"):
        viz.new_recording(tmp_path / "x.txt")
    rec = viz.new_recording(tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="pose"):
        viz.log_pose(rec, "a", [1.0, 2.0])
    with pytest.raises(ValueError, match="phi"):
        viz.log_sdf_image(rec, "b", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="object_pose"):
        viz.record_push_episode(rec, "p", {"object_pose": np.zeros((3, 2)), "pusher_xy": np.zeros((3, 2))})
