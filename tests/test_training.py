"""Unit tests of warp_sdf.training: models, H_F and its gradients, rendering, point clouds, checkpoints.

No dataset and no Newton here (see test_training_loop.py for the jobs).
"""

import math
import os
import pickle

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.data import (
    Prefetcher,
    batch_positions,
    circle_points,
    footprint_points,
    render_push_batch,
    split_scenes,
)
from warp_sdf.training.functionals import dynamics_loss, h_f, h_f_poses, model_inputs
from warp_sdf.training.models import (
    DynamicsUNet,
    IdentityDynamics,
    PointNetDynamics,
    RigidDynamics,
    build_dynamics_model,
    parameter_count,
)

PAPER = dict(grid_lo=(-0.35, -0.35), grid_hi=(0.35, 0.35), grid_shape=(140, 140))


# ---------------------------------------------------------------------------- models


def test_flow_model_is_small_and_starts_at_identity(device):
    m = build_dynamics_model("flow", **PAPER).to(device)
    assert parameter_count(m) < 1_000_000
    g = torch.Generator().manual_seed(1)
    x = {"object_sdf": (torch.randn(2, 1, 140, 140, generator=g) * 0.1).to(device),
         "pusher_sdf": (torch.randn(2, 2, 140, 140, generator=g) * 0.1).to(device)}
    # zero-initialised head: an untrained F_flow is exactly phi1_t = phi1_{t-1}
    torch.testing.assert_close(m(x), x["object_sdf"][:, 0], rtol=0, atol=0)
    torch.testing.assert_close(IdentityDynamics()(x), x["object_sdf"][:, 0], rtol=0, atol=0)


@pytest.mark.parametrize("shape", [(37, 53), (48, 48)])
def test_unet_any_grid_size_and_history(shape):
    torch.manual_seed(0)
    m = DynamicsUNet(history=2, form="direct")
    x = {"object_sdf": torch.randn(3, 2, *shape), "pusher_sdf": torch.randn(3, 3, *shape)}
    y = m(x)
    assert y.shape == (3, *shape)
    # per-sample independence (group norm, no batch statistics): one sample alone gives the same output
    torch.testing.assert_close(m({k: v[1:2] for k, v in x.items()}), y[1:2], rtol=1e-5, atol=1e-6)


def test_rigid_model_moves_the_object_rigidly():
    """F_rigid starts at the identity; with a planted step (u, delta) its output is the object moved by
    it: a box posed at q0 comes out as the box posed at (q0.xy + u, q0.theta + delta), rendered
    independently from the body-frame SDF; the step's gradient reaches the head."""
    grid = ws.Grid((-0.35, -0.35), (0.35, 0.35), (70, 70))
    m = RigidDynamics(grid.lo, grid.hi, grid.shape, channels=(8, 16))
    body = ws.sdf_box(grid, half_extents=(0.05, 0.03))
    q0 = torch.tensor([[0.06, -0.04, 0.4], [-0.1, 0.12, -1.0]])
    phi = ws.transform(body, grid, q0)
    pusher = ws.transform(ws.sdf_sphere(grid, radius=0.02), grid, torch.tensor([[0.15, -0.04, 0.0], [-0.1, 0.2, 0.0]]))
    x = {"object_sdf": phi[:, None], "pusher_sdf": torch.stack([pusher, pusher], 1)}
    torch.testing.assert_close(m(x), phi, rtol=0, atol=0)
    u, delta = torch.tensor([0.012, -0.007]), 0.15
    with torch.no_grad():
        m.head[-1].bias.copy_(torch.tensor([u[0] / m.step_scale, u[1] / m.step_scale, delta / m.rotation_scale]))
    got = m(x)
    want = ws.transform(body, grid, q0 + torch.tensor([u[0], u[1], delta]))
    near = want.abs() < 0.05  # away from the grid's edges, where both renderings clamp
    rms = lambda a, b: float((a - b).detach()[near].square().mean().sqrt())  # noqa: E731
    assert rms(got, want) < 6e-4  # two bilinear resamplings of a 1 cm grid (corners: up to 3 mm)
    no_turn = ws.transform(body, grid, q0 + torch.tensor([u[0], u[1], 0.0]))
    assert rms(got, no_turn) > 5 * rms(got, want)  # the rotation is there, about the centroid
    torch.testing.assert_close(m.centroid(phi), q0[:, :2], rtol=0, atol=1e-3)
    (got - want).square().mean().backward()
    assert m.head[-1].bias.grad.abs().min() > 0


def test_occupancy_model_refuses_flow_form():
    with pytest.raises(ValueError, match="direct"):
        DynamicsUNet(form="flow", representation="occupancy")


def test_pointnet_is_order_invariant():
    torch.manual_seed(0)
    m = PointNetDynamics((30, 30), (-0.3, -0.3), (0.3, 0.3), history=1, decoder_channels=(16, 8, 8))
    pts_o, pts_p = torch.rand(2, 1, 20, 2) * 0.2, torch.rand(2, 2, 20, 2) * 0.2
    y = m({"object_points": pts_o, "pusher_points": pts_p})
    assert y.shape == (2, 30, 30)
    perm = torch.randperm(20)
    y2 = m({"object_points": pts_o[:, :, perm], "pusher_points": pts_p[:, :, perm]})
    torch.testing.assert_close(y, y2, rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------- H_F


class _StubModel(torch.nn.Module):
    """A small fixed nonlinear SDF-input model (float64) standing in for a trained F_flow."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.w1 = torch.nn.Parameter(torch.randn(4, 3, 3, 3, generator=g, dtype=torch.float64) * 0.3)
        self.w2 = torch.nn.Parameter(torch.randn(1, 4, 3, 3, generator=g, dtype=torch.float64) * 0.3)

    def forward(self, x):
        z = torch.cat([x["object_sdf"], x["pusher_sdf"]], dim=1) * 10
        h = torch.tanh(torch.nn.functional.conv2d(z, self.w1, padding=1))
        return x["object_sdf"][:, -1] + 0.01 * torch.nn.functional.conv2d(h, self.w2, padding=1)[:, 0]


def _tiny_scene(device="cpu"):
    grid = ws.Grid((-0.2, -0.2), (0.2, 0.2), (24, 24))
    box = ws.sdf_box(grid, half_extents=(0.05, 0.03), dtype=torch.float64, device=device)
    disc = ws.sdf_sphere(grid, radius=0.02, dtype=torch.float64, device=device)
    g = torch.Generator().manual_seed(7)
    # random poses: never on the lattice, where bilinear interpolation has kinks
    q1p = torch.cat([torch.rand(3, 2, generator=g, dtype=torch.float64) * 0.06 - 0.03,
                     torch.rand(3, 1, generator=g, dtype=torch.float64) * 2 - 1], dim=1)
    q1 = q1p + torch.rand(3, 3, generator=g, dtype=torch.float64) * 0.01
    q2p = torch.rand(3, 2, generator=g, dtype=torch.float64) * 0.1 - 0.05 + torch.tensor([-0.09, 0.0], dtype=torch.float64)
    q2 = q2p + torch.rand(3, 2, generator=g, dtype=torch.float64) * 0.01
    return grid, box, disc, tuple(q.to(device) for q in (q1p, q1, q2p, q2))


def test_h_f_is_the_integral_of_eq5():
    grid, box, disc, (q1p, q1, q2p, q2) = _tiny_scene()
    model = _StubModel()
    phi1p, phi1 = ws.transform(box, grid, q1p), ws.transform(box, grid, q1)
    z = torch.zeros_like(q2p[:, :1])
    phi2p, phi2 = ws.transform(disc, grid, torch.cat([q2p, z], 1)), ws.transform(disc, grid, torch.cat([q2, z], 1))
    H = h_f(model, phi1p, phi1, phi2p, phi2, grid)
    inputs = {"object_sdf": phi1p[:, None], "pusher_sdf": torch.stack([phi2p, phi2], 1)}
    ref = ((phi1 - model(inputs)) ** 2).sum(dim=(1, 2)) * (0.4 / 23) ** 2
    torch.testing.assert_close(H, ref, rtol=1e-12, atol=0)
    # identity model: H_F is the squared L2 distance between phi1_t and phi1_{t-1}
    H_id = h_f(IdentityDynamics(), phi1p, phi1, phi2p, phi2, grid)
    torch.testing.assert_close(H_id, ((phi1 - phi1p) ** 2).sum(dim=(1, 2)) * grid.cell_volume, rtol=1e-12, atol=0)
    # the convenience form renders the same SDFs
    torch.testing.assert_close(h_f_poses(model, box, disc, q1p, q1, q2p, q2, grid), H, rtol=1e-12, atol=0)
    # training loss = H_F / |X_h| in mm^2, batch mean
    area = grid.node_count * grid.cell_volume
    pred = model(model_inputs(phi1p, phi2p, phi2, grid))
    torch.testing.assert_close(dynamics_loss(pred, phi1), (H / area).mean() * 1e6, rtol=1e-12, atol=0)


def test_h_f_poses_gradients_match_central_differences(device):
    grid, box, disc, qs = _tiny_scene(device)
    model = _StubModel().to(device)
    qs = [q.clone().requires_grad_(True) for q in qs]
    H = h_f_poses(model, box, disc, *qs, grid)
    weights = torch.tensor([1.0, -0.7, 0.4], dtype=torch.float64, device=device)
    (H * weights).sum().backward()
    eps = 1e-6
    for i, (q, name) in enumerate(zip(qs, ("q1_prev", "q1", "q2_prev", "q2"))):
        fd = torch.zeros_like(q.detach())
        for b in range(q.shape[0]):
            for k in range(q.shape[1]):
                args = [x.detach().clone() for x in qs]
                args[i][b, k] += eps
                hp = (h_f_poses(model, box, disc, *args, grid) * weights).sum()
                args[i][b, k] -= 2 * eps
                hm = (h_f_poses(model, box, disc, *args, grid) * weights).sum()
                fd[b, k] = (hp - hm) / (2 * eps)
        assert fd.abs().max() > 0, name
        torch.testing.assert_close(q.grad, fd, rtol=1e-4, atol=1e-4 * float(fd.abs().max().detach()), msg=name)


def test_h_f_gradient_reaches_the_body_frame_sdf():
    grid, box, disc, qs = _tiny_scene()
    model = _StubModel()
    box = box.clone().requires_grad_(True)
    h_f_poses(model, box, disc, *qs, grid).sum().backward()
    g = box.grad
    # a node's value moves H_F through every render; spot-check three nodes by differences
    for i, j in ((12, 12), (10, 14), (15, 9)):
        d = torch.zeros_like(box)
        d[i, j] = 1e-6
        fd = (h_f_poses(model, box.detach() + d, disc, *qs, grid).sum()
              - h_f_poses(model, box.detach() - d, disc, *qs, grid).sum()) / 2e-6
        torch.testing.assert_close(g[i, j], fd, rtol=1e-5, atol=1e-12)


# ---------------------------------------------------------------------------- rendering and representations


def _square_batch(B=3, M=16):
    fp = np.full((B, 8, 2), np.nan, np.float32)
    fp[:, :4] = [[-0.04, -0.02], [0.04, -0.02], [0.04, 0.02], [-0.04, 0.02]]
    return fp, np.full(B, 4, np.int32)


def test_footprint_points_lie_evenly_on_the_polygon():
    fp, cnt = _square_batch()
    # an L-shape (6 vertices) in the last row
    fp[2, :6] = [[0, 0], [0.06, 0], [0.06, 0.02], [0.02, 0.02], [0.02, 0.05], [0, 0.05]]
    cnt[2] = 6
    M = 24
    pts = footprint_points(torch.from_numpy(fp).double(), torch.from_numpy(cnt), M, phase=0.5)
    for b in range(3):
        poly = torch.from_numpy(fp[b, : cnt[b]]).double()
        a, c = poly, torch.roll(poly, -1, 0)
        # distance of every point to the nearest edge is zero
        ab = c - a
        t = (((pts[b][:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
        d = (pts[b][:, None] - (a[None] + t[..., None] * ab[None])).norm(dim=-1).min(dim=1).values
        torch.testing.assert_close(d, torch.zeros(M, dtype=torch.float64), rtol=0, atol=1e-9)
        perim = float(ab.norm(dim=1).sum())
        # consecutive points are perim / M apart along the boundary: first point at perim/(2M)
        assert math.isclose(float((pts[b][0] - poly[0]).norm()), perim / (2 * M), rel_tol=1e-9)
    circ = circle_points(torch.tensor([0.02, 0.03], dtype=torch.float64), 10, 0.0)
    torch.testing.assert_close(circ.norm(dim=-1), torch.tensor([[0.02] * 10, [0.03] * 10], dtype=torch.float64))


def test_render_push_batch_matches_transform_and_representations(device):
    grid = ws.Grid((-0.3, -0.3), (0.3, 0.3), (40, 40))
    fp, cnt = _square_batch(B=2)
    box = ws.sdf_box(grid, half_extents=(0.04, 0.02))
    disc = ws.sdf_sphere(grid, radius=0.015)
    batch = {
        "sdf_object": np.stack([box.numpy()] * 2), "sdf_pusher": np.stack([disc.numpy()] * 2),
        "object_pose": np.array([[[0.01, 0.02, 0.3], [0.015, 0.021, 0.32]],
                                 [[-0.05, 0.0, -1.0], [-0.04, 0.0, -1.0]]], np.float32),
        "pusher_xy": np.array([[[-0.07, 0.02], [-0.06, 0.02]], [[-0.12, 0.0], [-0.11, 0.0]]], np.float32),
        "contact": np.array([True, False]), "footprint": fp, "footprint_count": cnt,
        "pusher_radius": np.array([0.015, 0.015], np.float32),
    }
    inputs, target, contact = render_push_batch(batch, grid, device, ("sdf", "occupancy", "points"), point_count=32)
    inputs = {k: v.cpu() for k, v in inputs.items()}
    target, contact = target.cpu(), contact.cpu()
    q = torch.from_numpy(batch["object_pose"])
    tol = 0.0 if device == "cpu" else 1e-6  # CPU reference; CUDA may round the interpolation differently
    torch.testing.assert_close(inputs["object_sdf"][:, 0], ws.transform(box, grid, q[:, 0]), rtol=0, atol=tol)
    torch.testing.assert_close(target, ws.transform(box, grid, q[:, 1]), rtol=0, atol=tol)
    pq = torch.cat([torch.from_numpy(batch["pusher_xy"]), torch.zeros(2, 2, 1)], -1)
    torch.testing.assert_close(inputs["pusher_sdf"], ws.transform(disc, grid, pq), rtol=0, atol=tol)
    torch.testing.assert_close(inputs["object_occupancy"], (inputs["object_sdf"] < 0).float(), rtol=0, atol=0)
    assert contact.tolist() == [True, False]
    # surface points, mapped back to the body frame by the inverse pose, lie on the footprint's edges
    pts = inputs["object_points"][:, 0].double()
    qd = q[:, 0].double()
    c, s = torch.cos(qd[:, 2])[:, None], torch.sin(qd[:, 2])[:, None]
    rel = pts - qd[:, None, :2]
    body = torch.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    on_x = (body[..., 0].abs() - 0.04).abs() < 1e-6
    on_y = (body[..., 1].abs() - 0.02).abs() < 1e-6
    assert bool((on_x | on_y).all())
    assert bool(((body[..., 0].abs() <= 0.04 + 1e-6) & (body[..., 1].abs() <= 0.02 + 1e-6)).all())
    d = (inputs["pusher_points"] - torch.from_numpy(batch["pusher_xy"])[:, :, None]).norm(dim=-1)
    torch.testing.assert_close(d, torch.full_like(d, 0.015), rtol=1e-5, atol=1e-7)


def test_split_scenes_is_seeded_and_disjoint():
    ids = np.repeat(np.arange(50), 7)
    tr, va = split_scenes(ids, 0.2, seed=4)
    assert len(va) == 10 and len(tr) == 40 and not set(tr) & set(va)
    tr2, va2 = split_scenes(ids[::-1], 0.2, seed=4)
    assert np.array_equal(va, va2)
    assert not np.array_equal(va, split_scenes(ids, 0.2, seed=5)[1])


def test_batch_positions_walk_the_epoch_stream():
    got = batch_positions(2, 4, 10)  # items 8..11: 8, 9 of epoch 0, then 0, 1 of epoch 1
    assert [(e, p.tolist()) for e, p in got] == [(0, [8, 9]), (1, [0, 1])]
    flat = [x for s in range(5) for e, p in batch_positions(s, 4, 10) for x in (e * 10 + p).tolist()]
    assert flat == list(range(20))


def test_prefetcher_keeps_order_and_raises():
    assert list(Prefetcher(lambda i: i * i, range(6))) == [0, 1, 4, 9, 16, 25]

    def bad(i):
        if i == 3:
            raise KeyError("boom")
        return i

    with pytest.raises(KeyError, match="boom"):
        list(Prefetcher(bad, range(6)))


# ---------------------------------------------------------------------------- checkpoints


def _saved(tmp_path):
    torch.manual_seed(0)
    m = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2)
    m(torch.randn(5, 3)).sum().backward()
    opt.step()
    path = tmp_path / "ck.pt"
    ckpt.save_checkpoint(path, {"job": "dynamics", "step": 7}, m.state_dict(), opt.state_dict(), ckpt.rng_state(),
                         {"split.val_scenes": torch.arange(4)})
    return path, m, opt


def test_checkpoint_round_trip(tmp_path):
    path, m, opt = _saved(tmp_path)
    draws = (np.random.rand(3), torch.rand(3))
    ck = ckpt.load_checkpoint(path, job="dynamics")
    assert ck.meta["step"] == 7 and ck.path == str(path)
    for k, v in m.state_dict().items():
        torch.testing.assert_close(ck["model"][k], v, rtol=0, atol=0)
    opt2 = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters())
    opt2.load_state_dict(ck["optimizer"])
    torch.testing.assert_close(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    ckpt.set_rng_state(ck.meta["rng"], ck["rng"])  # the draws after saving repeat
    np.testing.assert_array_equal(np.random.rand(3), draws[0])
    torch.testing.assert_close(torch.rand(3), draws[1], rtol=0, atol=0)
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]  # no temporary left
    with pytest.raises(ckpt.CheckpointError, match="'dynamics' checkpoint, but this command needs a 'hang'"):
        ckpt.load_checkpoint(path, job="hang")


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("how", ["torch_save", "raw_pickle"])
def test_checkpoint_refuses_code(tmp_path, how):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    payload = {"format": ckpt.CHECKPOINT_FORMAT, "format_version": 1, "meta": "{}", "x": _RunsCode(marker)}
    if how == "torch_save":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload))
    with pytest.raises(ckpt.CheckpointError, match=r"evil\.pt: refused: not a plain-data checkpoint"):
        ckpt.load_checkpoint(path)
    assert not marker.exists()


def test_checkpoint_truncated_foreign_missing(tmp_path):
    path, _, _ = _saved(tmp_path)
    data = path.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ckpt.CheckpointError, match=r"trunc\.pt: truncated or corrupt checkpoint"):
        ckpt.load_checkpoint(trunc)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    with pytest.raises(ckpt.CheckpointError, match=r"foreign\.pt: not a warp-sdf checkpoint"):
        ckpt.load_checkpoint(foreign)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    with pytest.raises(ckpt.CheckpointError, match=r"notes\.pt: not a warp-sdf checkpoint"):
        ckpt.load_checkpoint(text)
    with pytest.raises(ckpt.CheckpointError, match=r"nothere\.pt: checkpoint not found"):
        ckpt.load_checkpoint(tmp_path / "nothere.pt")


def test_checkpoint_failed_write_keeps_the_old_file(tmp_path):
    path, m, _ = _saved(tmp_path)
    before = path.read_bytes()
    with pytest.raises(ValueError):  # NaN metadata is refused before anything is written
        ckpt.save_checkpoint(path, {"job": "dynamics", "bad": float("nan")}, m.state_dict())

    with pytest.raises(Exception):
        ckpt.save_checkpoint(path, {"job": "dynamics"}, {"w": object()})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]


# ---------------------------------------------------------------------------- the shipped checkpoint


def test_shipped_flow_checkpoint_predicts_pushing():
    from warp_sdf.training.dynamics import load_dynamics_model
    from warp_sdf.training.evaluate import SHIPPED_CHECKPOINT

    assert SHIPPED_CHECKPOINT.stat().st_size < 4_000_000
    ck = ckpt.load_checkpoint(SHIPPED_CHECKPOINT, job="dynamics")
    for key in ("config", "dataset", "split", "source", "command", "machine", "model_spec"):
        assert key in ck.meta, key
    assert len(ck.meta["dataset"]["manifest_sha256"]) == 64 and "optimizer" not in ck
    model, spec = load_dynamics_model(ck)
    assert spec["kind"] == "flow" and spec["grid"]["shape"] == [140, 140] and parameter_count(model) < 1_000_000
    grid = ws.Grid(spec["grid"]["lo"], spec["grid"]["hi"], spec["grid"]["shape"])
    box = ws.sdf_box(grid, half_extents=(0.04, 0.025))
    disc = ws.sdf_sphere(grid, radius=0.02)
    q1p = torch.tensor([[0.01, 0.003, 0.1]])
    # the pusher moves one data step (the push task's pusher speed x dt, 21 mm: the model has
    # seen no other push speed), and H_F is read at object shifts of 0, 1/2, 4/5 and 1 step
    from warp_sdf.sim.tasks import PushTask

    data_step = PushTask().pusher_speed * PushTask().dt
    shifts = data_step * torch.tensor([0.0, 0.5, 0.8, 1.0])

    def h_of_shift(q2p):  # H_F as a function of how far the object moves along +x in one step
        q2 = q2p + torch.tensor([[data_step, 0.0]])
        with torch.no_grad():
            return torch.stack([h_f_poses(model, box, disc, q1p, q1p + torch.tensor([[d, 0.0, 0.0]]), q2p, q2, grid)[0]
                                for d in shifts])

    touching = h_of_shift(torch.tensor([[0.01 - 0.04 - 0.02 - 0.001, 0.003]]))  # 1 mm behind the box's -x face
    far = h_of_shift(torch.tensor([[-0.25, 0.2]]))
    # pushed: the object is predicted to move with the pusher (a shift of most of a step fits 10x better than none)
    assert touching[2:].min() < 0.1 * touching[0]
    # not touched: it is predicted to stay
    assert far[0] < 0.1 * far[2:].min()
