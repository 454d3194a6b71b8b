"""The hang job end to end on tiny real hang datasets (warp-sdf datagen hang, small preset).

Metrics against brute-force references, rendering against the documented frame rule,
H_hang's pose gradient against central differences, a real training run, exact
resume after a kill, the baselines, evaluation against a per-sample computation,
refusals, the command line, and DDP with two gloo processes.
"""

import csv
import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf.errors import UsageError
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.hang import (HangTask, HangTrainConfig, h_hang, h_hang_points, load_hang_model,
                                    render_hang_batch)
from warp_sdf.training.hang_eval import (average_precision, classifier_metrics, evaluate_hang, roc_auc,
                                         threshold_metrics)
from warp_sdf.training.hang_models import HangCNN, HangPointNet
from warp_sdf.training.train import RunOptions, train


@pytest.fixture(scope="module")
def hang_data(tmp_path_factory):
    from warp_sdf.sim import datagen

    root = tmp_path_factory.mktemp("hang")
    cfg = dataclasses.replace(datagen.hang_config("small"), splits={"train": 4, "test": 2, "eval": 2})
    datagen.generate("hang", cfg, 0, root / "small", workers=1, progress=False)
    return root / "small"


def _config(data, **kw):
    base = dict(data=str(data), max_steps=8, batch_size=4, lr=3e-3, warmup_steps=2, val_every=4, checkpoint_every=2,
                log_every=1, val_max_samples=64, channels=(4, 8), hidden=8, point_count=16)
    base.update(kw)
    return HangTrainConfig(**base)


def _opts(out, **kw):
    return RunOptions(out=str(out), device="cpu", progress=False, threads=1, **kw)


def _curves(run):
    with open(run / "curves.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------- metrics


def _brute_auc(s, y):
    pos, neg = s[y], s[~y]
    wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


def _brute_ap(s, y):
    total, prev_recall = 0.0, 0.0
    for t in sorted(set(s.tolist()), reverse=True):
        pred = s >= t
        tp = (pred & y).sum()
        recall = tp / y.sum()
        total += (recall - prev_recall) * tp / pred.sum()
        prev_recall = recall
    return total


@pytest.mark.parametrize("seed", range(6))
def test_roc_auc_and_average_precision_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 60))
    y = rng.random(n) < rng.uniform(0.1, 0.6)
    y[0], y[1] = True, False
    # rounded scores: many ties, inside and across the classes
    s = np.round(rng.normal(size=n) + 0.8 * y, 1 if seed % 2 else 3)
    assert roc_auc(s, y) == pytest.approx(_brute_auc(s, y), abs=1e-12)
    assert average_precision(s, y) == pytest.approx(_brute_ap(s, y), abs=1e-12)
    # monotone transforms change neither
    assert roc_auc(1 / (1 + np.exp(-s)), y) == pytest.approx(roc_auc(s, y), abs=1e-12)


def test_metric_edge_cases_and_hand_values():
    assert roc_auc([0.1, 0.2], [True, True]) is None and average_precision([0.1, 0.2], [False, False]) is None
    assert roc_auc([3.0, 1.0, 2.0], [True, False, False]) == 1.0
    assert roc_auc([1.0, 1.0], [True, False]) == 0.5
    # ranking p, n, p: precision 1 at recall 1/2, 2/3 at recall 1
    assert average_precision([3.0, 2.0, 1.0], [True, False, True]) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    logits = np.array([2.0, -1.0, 0.1, -0.1, 3.0])
    y = np.array([True, True, False, False, False])
    t = threshold_metrics(logits, y, 0.5)  # predicted: 0, 2, 4
    assert (t["tp"], t["fp"], t["tn"], t["fn"]) == (1, 2, 1, 1)
    assert t["precision"] == pytest.approx(1 / 3) and t["recall"] == 0.5 and t["accuracy"] == 0.4
    assert t["f1"] == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5)) and t["h_threshold"] == pytest.approx(math.log(2))
    t9 = threshold_metrics(logits, y, 0.9)  # logit >= log 9 = 2.197: only 4
    assert (t9["tp"], t9["fp"]) == (0, 1) and t9["precision"] == 0.0 and t9["f1"] == 0.0
    none = threshold_metrics(logits, y, 0.999)
    assert none["precision"] is None and none["recall"] == 0.0
    m = classifier_metrics(logits, y, 0.5)
    assert m["count"] == 5 and m["positive_rate"] == 0.4 and len(m["at_thresholds"]) == 5
    with pytest.raises(ValueError, match="probability"):
        threshold_metrics(logits, y, 1.0)


# ---------------------------------------------------------------------------- rendering and H_hang


def test_render_follows_the_frame_rule_and_mirror(hang_data):
    from warp_sdf.sim.storage import open_dataset
    from warp_sdf.sim.tasks import mug_grid_pose

    hs = open_dataset(hang_data).hang_samples("train")
    b = hs.read(np.arange(0, len(hs), 2))
    inp = render_hang_batch(b, "cpu")
    shape = b["sdf_mug"].shape[1:]
    for i in range(len(b["scene"])):  # one scene at a time on its own grid, as docs/datasets.md writes it
        g = ws.Grid(b["grid_lo"][i], b["grid_hi"][i], shape)
        ref = ws.transform(torch.from_numpy(b["sdf_mug"][i]), g,
                           torch.from_numpy(mug_grid_pose(b["mug_pose"][i], b["grid_lo"][i], b["grid_hi"][i])))
        torch.testing.assert_close(inp["mug_sdf"][i], ref, atol=2e-6, rtol=0)
        torch.testing.assert_close(inp["hook_sdf"][i], torch.from_numpy(b["sdf_hook"][i]))
    # the y-mirror augmentation is the mug at the mirrored pose (mug and hook symmetric in y)
    q = b["mug_pose"].copy()
    q[:, [1, 3, 5]] *= -1  # (x, -y, z), S R S with S = diag(1, -1, 1)
    mirrored = render_hang_batch(dict(b, mug_pose=q), "cpu")
    flipped = render_hang_batch(b, "cpu", flip=torch.ones(len(q), dtype=torch.bool))
    d = (mirrored["mug_sdf"] - flipped["mug_sdf"]).abs()
    assert float(d.max()) < 1.5e-3 and float(d.mean()) < 1e-4  # the meshes' marching-cubes asymmetry only
    assert float((flipped["hook_sdf"] - torch.from_numpy(b["sdf_hook"]).flip(-2)).abs().max()) == 0
    assert float((flipped["mug_sdf"] - inp["mug_sdf"]).abs().max()) > 1e-2  # the flip did something


@pytest.mark.parametrize("truncation", [0.0, 0.02])
def test_h_hang_value_and_pose_gradient(hang_data, truncation):
    from warp_sdf.sim.storage import open_dataset

    hs = open_dataset(hang_data).hang_samples("train")
    b = hs.read(np.arange(6))  # the six poses of scene 0
    grid = ws.Grid(b["grid_lo"][0], b["grid_hi"][0], b["sdf_mug"].shape[1:])
    torch.manual_seed(0)
    model = HangCNN("sdf", channels=(4, 8), hidden=8, truncation=truncation).double().eval()
    sdf_mug = torch.from_numpy(b["sdf_mug"][0]).double()
    sdf_hook = torch.from_numpy(b["sdf_hook"][0]).double()
    q0 = torch.from_numpy(b["mug_pose"][:4]).double()
    # the value: softplus(-logit) of the training rendering, one row at a time
    with torch.no_grad():
        h = h_hang(model, q0, sdf_mug, sdf_hook, grid)
        raw = {k: v[:4] for k, v in b.items()}
        inp = render_hang_batch(raw, "cpu")
        ref = torch.nn.functional.softplus(-model.double()({k: v.double() for k, v in inp.items()}))
    torch.testing.assert_close(h, ref, atol=1e-5, rtol=1e-5)  # float32 vs float64 rendering
    assert (h >= 0).all()
    with torch.no_grad():
        for i in range(4):
            torch.testing.assert_close(h_hang(model, q0[i:i + 1], sdf_mug, sdf_hook, grid)[0], h[i], atol=1e-12, rtol=0)
    # d H / d q for all rows at once vs central differences
    q = q0.clone().requires_grad_(True)
    h_hang(model, q, sdf_mug, sdf_hook, grid).sum().backward()
    g = q.grad.clone()
    # trilinear interpolation is piecewise linear: a small step rarely straddles a cell face
    eps = 1e-7
    fd = torch.zeros_like(g)
    with torch.no_grad():
        for j in range(7):
            dq = torch.zeros_like(q0)
            dq[:, j] = eps
            fd[:, j] = (h_hang(model, q0 + dq, sdf_mug, sdf_hook, grid)
                        - h_hang(model, q0 - dq, sdf_mug, sdf_hook, grid)) / (2 * eps)
    assert g[:, :3].abs().max() > 1e-3  # the pose moves H (not a test of zeros)
    torch.testing.assert_close(g, fd, atol=1e-6 + 1e-4 * float(fd.abs().max()), rtol=1e-3)


def test_occupancy_and_pointcloud_forms(hang_data):
    from warp_sdf.sim.storage import open_dataset

    hs = open_dataset(hang_data).hang_samples("train")
    b = hs.read(np.arange(3))
    grid = ws.Grid(b["grid_lo"][0], b["grid_hi"][0], b["sdf_mug"].shape[1:])
    occ = HangCNN("occupancy", channels=(4, 8), hidden=8)
    q = torch.from_numpy(b["mug_pose"]).requires_grad_(True)
    h = h_hang(occ, q, torch.from_numpy(b["sdf_mug"][0]), torch.from_numpy(b["sdf_hook"][0]), grid)
    h.sum().backward()
    assert q.grad is None and occ.head[-1].bias.grad is not None  # the signs carry no pose gradient
    # the point-cloud form: body points posed by q equal the training rendering's
    torch.manual_seed(0)
    pn = HangPointNet(0.5 * (grid.hi[0] - grid.lo[0]), feature=16, hidden=8)
    mp, hp = torch.randn(10, 3) * 0.03, torch.randn(10, 3) * 0.05 + torch.tensor(b["grid_lo"][0] + 0.16)
    raw = dict(b, mug_points=mp.expand(3, 10, 3).numpy(), hook_points=hp.expand(3, 10, 3).numpy())
    inp = render_hang_batch(raw, "cpu", ("points",), point_count=10)
    with torch.no_grad():
        ref = torch.nn.functional.softplus(-pn(inp))
        torch.testing.assert_close(h_hang_points(pn, torch.from_numpy(b["mug_pose"]), mp, hp, grid), ref)
    with pytest.raises(ValueError, match="point-cloud model"):
        h_hang(pn, q, torch.from_numpy(b["sdf_mug"][0]), torch.from_numpy(b["sdf_hook"][0]), grid)


def test_scene_points_lie_on_the_stored_shapes(hang_data):
    from warp_sdf.sim.storage import open_dataset
    from warp_sdf.sim.tasks import mug_body_grid
    from warp_sdf.training.hang import ScenePoints

    ds = open_dataset(hang_data)
    sp = ScenePoints(ds, ["eval"], 64)
    hs = ds.hang_samples("eval")
    b = hs.read([0])
    scene = int(b["scene"][0])
    mug, hook = sp.shapes(scene)
    assert mug.body_radius == pytest.approx(float(ds.array("scene.mug.body_radius", "eval")[0]))
    assert hook.family == str(ds.array("scene.hook.family", "eval")[0])
    pm, ph = sp.points(scene)
    assert pm.shape == ph.shape == (64, 3) and sp.points(scene)[0] is pm  # cached
    # on the analytic surfaces (the meshes are marching cubes at 1.5 mm)
    assert np.abs(mug.sdf_points(pm)).max() < 1e-3 and np.abs(hook.sdf_points(ph)).max() < 1e-3
    assert ((ph >= b["grid_lo"][0]) & (ph <= b["grid_hi"][0])).all()
    # and in the stored SDFs' frames: body frame for the mug, world frame for the hook
    shape = b["sdf_mug"].shape[1:]
    body = mug_body_grid(b["grid_lo"][0], b["grid_hi"][0], shape)
    world = ws.Grid(b["grid_lo"][0], b["grid_hi"][0], shape)
    on_mug = ws.sample(torch.from_numpy(b["sdf_mug"][0]), body, torch.from_numpy(pm)).abs()
    on_hook = ws.sample(torch.from_numpy(b["sdf_hook"][0]), world, torch.from_numpy(ph)).abs()
    spacing = max(world.spacing)  # 17 mm on the small preset's 20^3 grid: interpolation error only
    assert float(on_mug.mean()) < 0.25 * spacing and float(on_hook.mean()) < 0.25 * spacing
    assert float(ws.sample(torch.from_numpy(b["sdf_mug"][0]), body, torch.from_numpy(ph)).abs().mean()) > spacing


# ---------------------------------------------------------------------------- training


def test_tiny_training_run(hang_data, tmp_path):
    run = tmp_path / "run"
    cfg = _config(hang_data, max_steps=100, batch_size=8, val_every=50, checkpoint_every=50, channels=(8, 16),
                  hidden=16, lr=5e-3, warmup_steps=5)
    res = train(HangTask(), cfg, _opts(run))
    assert res["step"] == 100 and res["stopped"] is None
    rows = _curves(run)
    assert [int(r["step"]) for r in rows] == list(range(1, 101))
    loss = np.array([float(r["train_loss"]) for r in rows])
    assert np.isfinite(loss).all() and loss[-10:].mean() < 0.7 * loss[:10].mean()
    v = rows[-1]
    assert 0 <= float(v["val_roc_auc"]) <= 1 and float(v["val_loss"]) > 0
    assert (run / "train.rrd").stat().st_size > 0
    last = ckpt.load_checkpoint(run / "last.pt", job="hang")
    m = last.meta
    from warp_sdf.sim.storage import open_dataset

    ds = open_dataset(hang_data)
    y = ds.array("scene.success", "train").reshape(-1)
    assert m["step"] == 100 and m["config_class"] == "HangTrainConfig" and m["dataset"]["id"] == ds.manifest["id"]
    spec = m["model_spec"]
    assert spec["kind"] == "sdf" and spec["label"] == "success" and spec["grid"] == {"half_extent": 0.16, "shape": [20, 20, 20]}
    assert spec["pos_weight"] == pytest.approx((~y).sum() / y.sum()) and spec["h_threshold"] == pytest.approx(math.log(2))
    assert m["split"]["train_samples"] == 24 and m["split"]["val_samples_used"] == 12
    assert m["split"]["train_positives"] == int(y.sum()) and "optimizer" in last
    model, spec = load_hang_model(ckpt.load_checkpoint(run / "model.pt"))
    # it learned its training set (chance: 0.5 +- 0.18 with 3 positives in 24)
    res_train = evaluate_hang([str(run / "model.pt")], str(hang_data), split="train", progress=False)
    assert res_train["models"][0]["metrics"]["roc_auc"] > 0.9
    with pytest.raises(UsageError, match="pass --resume"):
        train(HangTask(), cfg, _opts(run))
    with pytest.raises(UsageError, match="another config.*pos_weight"):
        train(HangTask(), dataclasses.replace(cfg, pos_weight=3.0), _opts(run, resume=True))


class _Killed(Exception):
    pass


def test_resume_after_kill_is_exact(hang_data, tmp_path):
    cfg = _config(hang_data)  # flip_y on: the augmentation's draws must resume too
    full = tmp_path / "full"
    train(HangTask(), cfg, _opts(full, rerun=False))
    part = tmp_path / "part"

    def kill_at_5(step, loss):
        if step == 5:  # last checkpoint at step 4: step 5 is lost, as with a SIGKILL
            raise _Killed()

    with pytest.raises(_Killed):
        train(HangTask(), cfg, _opts(part, rerun=False), on_step=kill_at_5)
    assert ckpt.load_checkpoint(part / "last.pt").meta["step"] == 4
    r = train(HangTask(), cfg, _opts(part, resume=True, halt_at_step=7, rerun=False))
    assert r["stopped"] == "halt" and r["step"] == 7
    train(HangTask(), cfg, _opts(part, resume=True, rerun=False))
    a, b = _curves(full), _curves(part)
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for ra, rb in zip(a, b):
        for k in ra:
            if k.startswith("train_") or k.startswith("val_") or k == "lr":
                assert ra[k] == rb[k], (ra["step"], k)
    wa = ckpt.load_checkpoint(full / "model.pt")["model"]
    wb = ckpt.load_checkpoint(part / "model.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.mark.parametrize("kind", ["occupancy", "pointcloud"])
def test_baselines_train_and_evaluate(hang_data, tmp_path, kind):
    cfg = _config(hang_data, model=kind, max_steps=3, val_every=3, checkpoint_every=3)
    res = train(HangTask(), cfg, _opts(tmp_path / kind, rerun=False))
    assert res["step"] == 3 and res["val"]["val_loss"] > 0
    ck = ckpt.load_checkpoint(tmp_path / kind / "model.pt")
    assert load_hang_model(ck)[1]["kind"] == kind
    out = evaluate_hang([str(tmp_path / kind / "model.pt")], str(hang_data), split="eval", progress=False)
    assert out["models"][0]["model"] == kind and out["samples"]["evaluated"] == 12


def _without(src, dst, key):
    """A copy of a real hang dataset without the array ``scene.<key>`` (as written before it existed)."""
    from warp_sdf.sim.storage import DatasetWriter, open_dataset

    ds = open_dataset(src)
    w = DatasetWriter(dst, "hang", ds.config, ds.seed, planned_shards=len(ds.shards))
    for k, info in enumerate(ds.shards):
        a = ds.load_shard(info)
        scene = {name[6:]: np.array(v) for name, v in a.items() if name.startswith("scene.") and name != f"scene.{key}"}
        w.record(w.write_shard_file(k, info.split, info.first_scene, scene))
    w.finish()
    return dst


def test_by_handle_label(hang_data, tmp_path):
    from warp_sdf.sim.storage import open_dataset

    ds = open_dataset(hang_data)
    y = ds.array("scene.by_handle", "train").reshape(-1)
    assert 0 < y.sum() < len(y)  # the datagen stores it (4 small-preset scenes hold a handle hang)
    assert not (y & ~ds.array("scene.success", "train").reshape(-1)).any()  # a subset of the successes
    cfg = _config(hang_data, label="by_handle", max_steps=2, val_every=2, checkpoint_every=2)
    task = HangTask()
    task.setup(cfg, "cpu", 0, 1)
    assert task.pos_weight == pytest.approx((~y).sum() / y.sum()) and task.train_positives == int(y.sum())
    raw = task.read([(0, np.arange(len(y)))])
    _, label = task.prepare(raw, torch.Generator().manual_seed(0))
    assert torch.equal(label.bool(), torch.from_numpy(raw["by_handle"])) and int(label.sum()) == int(y.sum())
    train(HangTask(), cfg, _opts(tmp_path / "run", rerun=False))
    res = evaluate_hang([str(tmp_path / "run" / "model.pt")], str(hang_data), split="eval", progress=False)
    row = res["models"][0]
    assert row["label"] == "by_handle" and set(row["against"]) == {"success", "by_handle"}
    assert row["metrics"] == row["against"]["by_handle"]
    assert res["samples"]["positives"]["by_handle"] == int(ds.array("scene.by_handle", "eval").sum())
    # a dataset written before by_handle existed: a clear refusal
    old = _without(hang_data, tmp_path / "old", "by_handle")
    with pytest.raises(UsageError, match="does not store the by_handle label"):
        train(HangTask(), dataclasses.replace(cfg, data=str(old)), _opts(tmp_path / "bh"))
    assert evaluate_hang([str(tmp_path / "run" / "model.pt")], str(old), split="eval",
                         progress=False)["models"][0]["metrics"] is None  # reported against success only


# ---------------------------------------------------------------------------- evaluation


def test_eval_against_direct_computation(hang_data, tmp_path):
    run = tmp_path / "run"
    train(HangTask(), _config(hang_data, max_steps=4, val_every=4, checkpoint_every=4), _opts(run, rerun=False))
    res = evaluate_hang([str(run / "model.pt")], str(hang_data), split="eval", batch_size=5, progress=False)
    json.dumps(res, allow_nan=False)
    from warp_sdf.sim.storage import open_dataset

    hs = open_dataset(hang_data).hang_samples("eval")
    model, spec = load_hang_model(ckpt.load_checkpoint(run / "model.pt"))
    h, y = [], []
    for i in range(len(hs)):  # one sample at a time through h_hang on its own scene grid
        b = hs[i]
        grid = ws.Grid(b["grid_lo"], b["grid_hi"], b["sdf_mug"].shape)
        with torch.no_grad():
            h.append(float(h_hang(model, torch.from_numpy(b["mug_pose"])[None], torch.from_numpy(b["sdf_mug"]),
                                  torch.from_numpy(b["sdf_hook"]), grid)[0]))
        y.append(bool(b["success"]))
    h, y = np.array(h), np.array(y)
    p = np.exp(-h)  # H = -log p
    pred = p >= 0.5
    r = res["models"][0]["metrics"]
    assert r["count"] == len(hs) == res["samples"]["evaluated"] and r["positive_rate"] == pytest.approx(y.mean())
    assert r["accuracy"] == pytest.approx((pred == y).mean())
    assert r["tp"] == int((pred & y).sum()) and r["fp"] == int((pred & ~y).sum())
    if r["precision"] is not None:
        assert r["precision"] == pytest.approx((pred & y).sum() / pred.sum())
    assert r["recall"] == pytest.approx((pred & y).sum() / y.sum())
    assert r["roc_auc"] == pytest.approx(_brute_auc(-h, y), abs=1e-6)
    assert r["pr_auc"] == pytest.approx(_brute_ap(-h, y), abs=1e-6)
    assert res["models"][0]["same_dataset_as_training"] is True  # the eval split of the training dataset


def test_eval_refusals_and_command_line(hang_data, tmp_path, capsys):
    from warp_sdf import cli

    run = tmp_path / "run"
    rc = cli.main(["train", "hang", "--data", str(hang_data), "--out", str(run), "--max-steps", "2", "--batch-size", "4",
                   "--channels", "4,8", "--hidden", "8", "--val-every", "2", "--checkpoint-every", "2",
                   "--device", "cpu", "--no-progress", "--no-rerun", "--threads", "1"])
    assert rc == 0 and (run / "model.pt").exists()
    assert "validation (test split) roc_auc" in capsys.readouterr().out
    out = tmp_path / "e.json"
    rc = cli.main(["eval", "hang", "--checkpoint", str(run / "model.pt"), "--data", str(hang_data), "--json", str(out),
                   "--device", "cpu", "--no-progress", "--threshold", "0.7", "--threads", "1"])
    assert rc == 0
    text = out.read_text()
    assert "NaN" not in text
    res = json.loads(text)
    assert res["data"]["split"] == "eval" and res["models"][0]["threshold"] == 0.7
    assert res["models"][0]["threshold_source"] == "--threshold"
    # a checkpoint made on another grid
    ck = ckpt.load_checkpoint(run / "model.pt")
    meta = dict(ck.meta)
    meta["model_spec"] = dict(meta["model_spec"], grid={"half_extent": 0.16, "shape": [48, 48, 48]})
    other = tmp_path / "paper_grid.pt"
    ckpt.save_checkpoint(other, meta, ck["model"])
    with pytest.raises(UsageError, match=r"grid mismatch: checkpoint .*paper_grid\.pt.*shape=\[48, 48, 48\].*"
                                         r"dataset .*small has X_h half_extent=0.16 shape=\[20, 20, 20\]"):
        evaluate_hang([str(other)], str(hang_data), progress=False)
    with pytest.raises(UsageError, match=r"no 'validation' split \(it has "):
        evaluate_hang([str(run / "model.pt")], str(hang_data), split="validation", progress=False)
    # a push dataset, a dynamics checkpoint, a truncated file
    from warp_sdf.sim import datagen

    push = tmp_path / "push"
    datagen.generate("push", dataclasses.replace(datagen.push_config("small"), splits={"train": 1}), 0, push,
                     workers=1, progress=False)
    with pytest.raises(UsageError, match=r"'push' dataset.*needs a hang dataset"):
        evaluate_hang([str(run / "model.pt")], str(push), progress=False)
    with pytest.raises(UsageError, match="needs a hang dataset"):
        train(HangTask(), _config(push), _opts(tmp_path / "r2"))
    dyn = tmp_path / "dyn.pt"
    ckpt.save_checkpoint(dyn, {"job": "dynamics"}, {})
    with pytest.raises(ckpt.CheckpointError, match="a 'dynamics' checkpoint, but this command needs a 'hang' one"):
        evaluate_hang([str(dyn)], str(hang_data), progress=False)
    bad = tmp_path / "cut.pt"
    bad.write_bytes((run / "model.pt").read_bytes()[:1000])
    capsys.readouterr()
    rc = cli.main(["eval", "hang", "--checkpoint", str(bad), "--data", str(hang_data), "--json", str(tmp_path / "o.json"),
                   "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cut.pt: truncated or corrupt checkpoint" in err[0]
    assert not (tmp_path / "o.json").exists()


def test_bench_train_covers_the_hang_job(hang_data):
    from warp_sdf.training.bench import bench_train

    from warp_sdf.training.bench import _overrides

    over = _overrides("hang", ["truncation=0.02", "flip_y=false"])
    assert over == {"truncation": 0.02, "flip_y": False}
    for bad in (["nope=1"], ["truncation=abc"], ["model=sdf"]):
        with pytest.raises(UsageError):
            _overrides("hang", bad)
    res = bench_train(str(hang_data), ["cpu"], model="sdf", batch_size=4, steps=2, warmup=1, job="hang", channels=(4, 8),
                      overrides=over)
    json.dumps(res, allow_nan=False)
    (r,) = res["results"]
    assert res["grid"] == {"half_extent": 0.16, "shape": [20, 20, 20]} and r["render_ms"] > 0 and 0 < r["render_share"] < 1
    assert res["overrides"] == over and res["model_spec"]["truncation"] == 0.02


@pytest.mark.slow
def test_ddp_two_gloo_processes_match_one_process(hang_data, tmp_path):
    args = ["--data", str(hang_data), "--max-steps", "4", "--batch-size", "4", "--lr", "3e-3", "--warmup-steps", "2",
            "--val-every", "4", "--checkpoint-every", "4", "--log-every", "1", "--channels", "4,8", "--hidden", "8",
            "--flip-y", "false", "--device", "cpu", "--no-progress", "--no-rerun", "--threads", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    one = subprocess.run([sys.executable, "-m", "warp_sdf.cli", "train", "hang", *args, "--out", str(tmp_path / "one")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          "-m", "warp_sdf.cli", "train", "hang", *args, "--out", str(tmp_path / "two")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = _curves(tmp_path / "one"), _curves(tmp_path / "two")
    assert len(a) == len(b) == 4
    np.testing.assert_allclose([float(r["train_loss"]) for r in b], [float(r["train_loss"]) for r in a], rtol=1e-4)
    np.testing.assert_allclose(float(b[-1]["val_loss"]), float(a[-1]["val_loss"]), rtol=1e-4)
    assert b[-1]["val_roc_auc"] == a[-1]["val_roc_auc"]
    assert ckpt.load_checkpoint(tmp_path / "two" / "last.pt").meta["world_size"] == 2
