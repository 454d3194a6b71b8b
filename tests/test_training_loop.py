"""The dynamics jobs end to end on tiny real push datasets (warp-sdf datagen push, small preset).

A real training run, exact resume after a kill, refusals, evaluation against an
independent computation, and DistributedDataParallel with two gloo processes.
"""

import csv
import dataclasses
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
from warp_sdf.training.dynamics import DynamicsTask, DynamicsTrainConfig, load_dynamics_model
from warp_sdf.training.evaluate import evaluate_dynamics
from warp_sdf.training.train import RunOptions, train


@pytest.fixture(scope="module")
def push_data(tmp_path_factory):
    from warp_sdf.sim import datagen

    root = tmp_path_factory.mktemp("push")
    cfg = dataclasses.replace(datagen.push_config("small"), splits={"train": 4})
    datagen.generate("push", cfg, 3, root / "train", workers=1, progress=False)
    datagen.generate("push", dataclasses.replace(cfg, splits={"train": 2}), 4, root / "eval", workers=1, progress=False)
    return root


def _config(push_data, **kw):
    base = dict(data=str(push_data / "train"), max_steps=8, batch_size=4, lr=3e-3, warmup_steps=2, val_every=4,
                checkpoint_every=2, log_every=1, val_fraction=0.25, val_max_samples=16, channels=(8, 16))
    base.update(kw)
    return DynamicsTrainConfig(**base)


def _opts(out, **kw):
    # one thread: on a shared, oversubscribed CPU two spinning threads run several times slower
    return RunOptions(out=str(out), device="cpu", progress=False, threads=1, **kw)


def _curves(run):
    with open(run / "curves.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_tiny_training_run(push_data, tmp_path):
    run = tmp_path / "run"
    cfg = _config(push_data, max_steps=40, batch_size=8, val_every=20, checkpoint_every=20, val_max_samples=32,
                  channels=(8, 16, 32, 32))
    res = train(DynamicsTask(), cfg, _opts(run))
    assert res["step"] == 40 and res["stopped"] is None
    rows = _curves(run)
    assert [int(r["step"]) for r in rows] == list(range(1, 41))
    loss = np.array([float(r["train_loss"]) for r in rows])
    assert np.isfinite(loss).all() and loss[-5:].mean() < 0.85 * loss[:5].mean()
    val = rows[-1]
    # F_flow starts at the identity (zero flow); 40 steps already predict contact steps better than it
    assert 0 < float(val["val_rmse_contact_mm"]) < 0.9 * float(val["val_identity_rmse_contact_mm"])
    assert (run / "train.rrd").stat().st_size > 0
    last = ckpt.load_checkpoint(run / "last.pt", job="dynamics")
    m = last.meta
    assert m["step"] == 40 and m["config"]["model"] == "flow" and m["config_class"] == "DynamicsTrainConfig"
    manifest = json.loads((push_data / "train" / "manifest.json").read_text())
    assert m["dataset"]["id"] == manifest["id"] and len(m["dataset"]["manifest_sha256"]) == 64
    assert "source" in m and isinstance(m["command"], list) and m["split"]["val_scenes"] == 1
    assert torch.equal(last["tensors"]["split.val_scenes"].sort().values,
                       last["tensors"]["split.val_scenes"]) and "optimizer" in last
    final = ckpt.load_checkpoint(run / "model.pt")
    assert "optimizer" not in final and "rng" not in final
    model, spec = load_dynamics_model(final)
    assert spec["kind"] == "flow" and spec["grid"]["shape"] == [48, 48]
    # a second run into the same directory is refused unless it resumes
    with pytest.raises(UsageError, match="pass --resume"):
        train(DynamicsTask(), cfg, _opts(run))
    with pytest.raises(UsageError, match="another config.*lr"):
        train(DynamicsTask(), dataclasses.replace(cfg, lr=1e-2, max_steps=20), _opts(run, resume=True))


class _Killed(Exception):
    pass


def test_resume_after_kill_is_exact(push_data, tmp_path):
    cfg = _config(push_data)
    full = tmp_path / "full"
    train(DynamicsTask(), cfg, _opts(full))

    part = tmp_path / "part"

    def kill_at_5(step, loss):
        if step == 5:  # last checkpoint at step 4: step 5 is lost, as with a SIGKILL
            raise _Killed()

    with pytest.raises(_Killed):
        train(DynamicsTask(), cfg, _opts(part), on_step=kill_at_5)
    assert ckpt.load_checkpoint(part / "last.pt").meta["step"] == 4
    r = train(DynamicsTask(), cfg, _opts(part, resume=True, halt_at_step=7))  # halted (checkpointed) at 7
    assert r["stopped"] == "halt" and r["step"] == 7
    train(DynamicsTask(), cfg, _opts(part, resume=True))

    a, b = _curves(full), _curves(part)
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for ra, rb in zip(a, b):
        for k in ra:
            if k.startswith("train_") or k.startswith("val_") or k == "lr":
                assert ra[k] == rb[k], (ra["step"], k)  # same text = same float, bit for bit
    wa = ckpt.load_checkpoint(full / "model.pt")["model"]
    wb = ckpt.load_checkpoint(part / "model.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.mark.parametrize("kind", ["direct", "occupancy", "pointcloud", "rigid"])
def test_baselines_train(push_data, tmp_path, kind):
    cfg = _config(push_data, model=kind, max_steps=3, val_every=3, checkpoint_every=3,
                  channels=(8, 8, 8) if kind == "pointcloud" else (8, 16), point_count=16)
    res = train(DynamicsTask(), cfg, _opts(tmp_path / kind, rerun=False))
    assert res["step"] == 3 and res["val"]["val_rmse_mm"] > 0
    assert load_dynamics_model(ckpt.load_checkpoint(tmp_path / kind / "model.pt"))[1]["kind"] == kind


def test_true_rigid_step_moves_the_object_to_its_pose_at_t(push_data):
    """The pose loss's target: F_rigid's own move by Newton's step (in its centroid parametrisation)
    turns the rendered SDF at t-1 into the rendered SDF at t, on real data samples, far better than
    the identity or a step without the rotation does."""
    from warp_sdf.training.dynamics import true_rigid_step
    from warp_sdf.training.models import RigidDynamics

    task = DynamicsTask()
    task.setup(_config(push_data, model="rigid"), "cpu", 0, 1)
    pairs = task.train_pairs
    raw = pairs.read(np.arange(len(pairs)))
    inputs, target, contact, poses = task.prepare(raw, torch.Generator().manual_seed(0))
    turn = (poses[:, 1, 2] - poses[:, 0, 2]).abs()
    keep = (turn > 0.01) & contact.bool()
    assert keep.sum() >= 4  # pushes that turn the object
    m = RigidDynamics(task.grid.lo, task.grid.hi, task.grid.shape, channels=(8, 16))
    phi = inputs["object_sdf"][keep, -1]
    c = m.centroid(phi)
    u, delta = true_rigid_step(poses[keep], c)
    moved = m.move(phi, u, delta, c)
    near = target[keep].abs() < 0.03
    rms = lambda a: float((a - target[keep])[near].square().mean().sqrt())  # noqa: E731
    assert rms(moved) < 1.5e-3  # two bilinear resamplings on the model grid
    assert rms(moved) < 0.5 * rms(phi)
    assert rms(moved) < rms(m.move(phi, u, torch.zeros_like(delta), c))
    torch.testing.assert_close(delta, turn[keep] * torch.sign(poses[keep, 1, 2] - poses[keep, 0, 2]))


def test_pose_weight_trains_the_rigid_step(push_data, tmp_path):
    """--pose-weight: the rigid step's supervised error is logged and falls; refused for a model with no step."""
    cfg = _config(push_data, model="rigid", pose_weight=1.0, max_steps=30, batch_size=8, val_every=30,
                  checkpoint_every=30, lr=5e-3)
    res = train(DynamicsTask(), cfg, _opts(tmp_path / "pose", rerun=False))
    assert res["step"] == 30
    rows = _curves(tmp_path / "pose")
    et = np.array([float(r["train_step_translation_mm"]) for r in rows])
    er = np.array([float(r["train_step_rotation_mrad"]) for r in rows])
    assert np.isfinite(et).all() and np.isfinite(er).all()
    assert et[-5:].mean() < 0.8 * et[:5].mean()
    with pytest.raises(UsageError, match="--model rigid"):
        DynamicsTask().setup(_config(push_data, model="flow", pose_weight=1.0), "cpu", 0, 1)


def test_init_starts_from_a_checkpoint_and_refuses_another_model(push_data, tmp_path):
    """--init: the model starts with the checkpoint's weights and the run records where they came from; a
    checkpoint of another model spec is refused in one line naming the field."""
    src = tmp_path / "src"
    train(DynamicsTask(), _config(push_data, max_steps=2, val_every=2, checkpoint_every=2), _opts(src, rerun=False))
    task = DynamicsTask()
    task.setup(_config(push_data, init=str(src / "model.pt")), "cpu", 0, 1)
    want = ckpt.load_checkpoint(src / "model.pt")["model"]
    got = task.build_model().state_dict()
    for k in want:
        assert torch.equal(got[k], want[k]), k
    from warp_sdf.sim.storage import sha256_file

    assert task.meta()["init"]["sha256"] == sha256_file(src / "model.pt")
    assert task.meta()["init"]["step"] == 2
    with pytest.raises(UsageError, match="its model differs.*channels"):
        DynamicsTask().setup(_config(push_data, init=str(src / "model.pt"), channels=(8, 8)), "cpu", 0, 1)


def test_eval_against_direct_computation(push_data, tmp_path):
    run = tmp_path / "run"
    train(DynamicsTask(), _config(push_data, max_steps=4, val_every=4, checkpoint_every=4), _opts(run, rerun=False))
    rrd = tmp_path / "eval.rrd"
    res = evaluate_dynamics([str(run / "model.pt")], str(push_data / "eval"), device="cpu", batch_size=5,
                            rerun=str(rrd), rerun_samples=2, progress=False)
    json.dumps(res, allow_nan=False)  # no bare NaN anywhere
    assert rrd.stat().st_size > 0
    from warp_sdf.sim.storage import open_dataset

    ds = open_dataset(push_data / "eval")
    pairs = ds.push_pairs(1)
    grid = ws.Grid(ds.config["grid_lo"], ds.config["grid_hi"], ds.config["grid_shape"])
    model, _ = load_dynamics_model(ckpt.load_checkpoint(run / "model.pt"))
    rm, ri, con = [], [], []
    for i in range(len(pairs)):  # one sample at a time, each render on its own
        b = pairs[i]
        phi = torch.from_numpy(b["sdf_object"])
        pq = torch.cat([torch.from_numpy(b["pusher_xy"]), torch.zeros(2, 1)], 1)
        prev = ws.transform(phi, grid, torch.from_numpy(b["object_pose"][0]))
        true = ws.transform(phi, grid, torch.from_numpy(b["object_pose"][1]))
        push = ws.transform(torch.from_numpy(b["sdf_pusher"]), grid, pq)
        with torch.no_grad():
            pred = model({"object_sdf": prev[None, None], "pusher_sdf": push[None]})[0]
        rm.append(float((pred - true).square().mean().sqrt()) * 1e3)
        ri.append(float((prev - true).square().mean().sqrt()) * 1e3)
        con.append(bool(b["contact"]))
    rm, ri, con = np.array(rm), np.array(ri), np.array(con)
    s = res["samples"]
    assert s["evaluated"] == len(pairs) == s["contact"] + s["no_contact"] and s["contact"] == con.sum()
    assert s["skipped_total"] == sum(pairs.skipped.values())
    row, ident = res["models"][0], res["identity"]
    for group, mask in (("contact", con), ("no_contact", ~con)):
        np.testing.assert_allclose(ident[group]["rmse_mean_mm"], ri[mask].mean(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(row[group]["rmse_mean_mm"], rm[mask].mean(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(row[group]["rmse_std_mm"], rm[mask].std(), rtol=1e-3, atol=1e-5)
    assert row["ratio_to_identity_contact"] == pytest.approx(rm[con].mean() / ri[con].mean(), rel=1e-4)
    assert not row["same_seed_as_training"]
    # the pose rows: the identity's errors are the true steps themselves (its gains 0)
    steps = np.array([pairs[i]["object_pose"][1] - pairs[i]["object_pose"][0] for i in range(len(pairs))])[con]
    ip = ident["pose"]
    assert ip["count"] == con.sum() and ip["translation_gain"] == 0 and ip["rotation_gain"] == 0
    np.testing.assert_allclose(ip["translation_error_mean_mm"], 1e3 * np.linalg.norm(steps[:, :2], axis=1).mean(),
                               rtol=1e-5)
    np.testing.assert_allclose(ip["rotation_error_mean_rad"], np.abs(steps[:, 2]).mean(), rtol=1e-4, atol=1e-7)
    assert row["pose"]["count"] == con.sum() and math.isfinite(row["pose"]["rotation_gain"])


class _TruthModel(torch.nn.Module):
    """Test stub: at its t-th call returns the rendered true SDF of row t of the windows (an oracle model)."""

    def __init__(self, truth):
        super().__init__()
        self.truth, self.calls = truth, 0
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, inputs):
        self.calls += 1
        return self.truth[:, self.calls].to(inputs["object_sdf"].dtype)


def test_open_loop_execution(push_data, tmp_path):
    """--open-loop: an oracle model executed open loop ends at Newton's poses (the fits and the bookkeeping);
    an untrained F_rigid (the identity at init) gets exactly the identity's row; a history-2 model is refused."""
    from warp_sdf.sim.storage import open_dataset
    from warp_sdf.training.evaluate import open_loop_poses

    ds = open_dataset(push_data / "eval")
    grid = ws.Grid(ds.config["grid_lo"], ds.config["grid_hi"], ds.config["grid_shape"])
    windows = ds.push_pairs(history=5)
    raw = windows.read(np.arange(min(6, len(windows))))
    q_true = torch.from_numpy(raw["object_pose"]).double()
    truth = ws.transform(torch.from_numpy(raw["sdf_object"]).double()[:, None], grid, q_true)
    got = open_loop_poses(_TruthModel(truth), grid, raw, grid, "cpu")
    assert got.shape == q_true.shape
    err = (got - q_true)[:, 1:]
    assert err[..., :2].abs().max() < 1e-3 and err[..., 2].abs().max() < 1e-2
    assert (q_true[:, -1, :2] - q_true[:, 0, :2]).norm(dim=1).max() > 0.02  # the windows do move the object

    run = tmp_path / "rigid"
    train(DynamicsTask(), _config(push_data, model="rigid", max_steps=1, lr=0.0, val_every=1, checkpoint_every=1),
          _opts(run, rerun=False))
    res = evaluate_dynamics([str(run / "model.pt")], str(push_data / "eval"), device="cpu", batch_size=4,
                            progress=False, open_loop=5, open_loop_samples=7)
    json.dumps(res, allow_nan=False)
    loop, row = res["open_loop"], res["models"][0]["open_loop"]
    assert loop["steps"] == 5 and loop["windows"] == min(7, loop["available"])
    for k in ("translation_error_mean_mm", "rotation_error_mean_rad"):
        assert row[k] == pytest.approx(loop["identity"][k], rel=1e-4, abs=1e-4)
    assert abs(row["translation_gain"]) < 1e-3 and loop["identity"]["translation_gain"] == 0
    src = tmp_path / "h2"
    train(DynamicsTask(), _config(push_data, history=2, max_steps=1, val_every=1, checkpoint_every=1),
          _opts(src, rerun=False))
    with pytest.raises(UsageError, match="history 1"):
        evaluate_dynamics([str(src / "model.pt")], str(push_data / "eval"), progress=False, open_loop=3)


def test_eval_refuses_mismatched_inputs(push_data, tmp_path, capsys):
    run = tmp_path / "run"
    train(DynamicsTask(), _config(push_data, max_steps=2, val_every=2, checkpoint_every=2), _opts(run, rerun=False))
    ck = ckpt.load_checkpoint(run / "model.pt")
    meta = dict(ck.meta)
    paper = {"lo": [-0.35, -0.35], "hi": [0.35, 0.35], "shape": [140, 140]}
    meta["model_spec"] = dict(meta["model_spec"], grid=paper)
    meta["dataset"] = dict(meta["dataset"], grid=paper)  # trained on a dataset with another X_h
    other = tmp_path / "paper_grid.pt"
    ckpt.save_checkpoint(other, meta, ck["model"])
    with pytest.raises(UsageError, match=r"grid mismatch: checkpoint .*paper_grid\.pt.*shape=\[140, 140\].*"
                                         r"dataset .*eval has X_h .*shape=\[48, 48\]"):
        evaluate_dynamics([str(other)], str(push_data / "eval"), device="cpu", progress=False)
    # a hang dataset given to the dynamics jobs
    from warp_sdf.sim.storage import DatasetWriter

    hang = tmp_path / "hang"
    w = DatasetWriter(hang, "hang", {"name": "tiny"}, 0, planned_shards=1)
    w.record(w.write_shard_file(0, "train", 0, {"x": np.zeros(1, np.float32)}))
    w.finish()
    with pytest.raises(UsageError, match=r"hang.* dataset.*needs a push dataset"):
        evaluate_dynamics([str(run / "model.pt")], str(hang), device="cpu", progress=False)
    with pytest.raises(UsageError, match="needs a push dataset"):
        train(DynamicsTask(), _config(push_data, data=str(hang)), _opts(tmp_path / "r2"))
    # the command line prints one line naming the file
    from warp_sdf import cli

    bad = tmp_path / "cut.pt"
    bad.write_bytes((run / "model.pt").read_bytes()[:1000])
    rc = cli.main(["eval", "dynamics", "--checkpoint", str(bad), "--data", str(push_data / "eval"),
                   "--json", str(tmp_path / "o.json"), "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cut.pt: truncated or corrupt checkpoint" in err[0]
    assert not (tmp_path / "o.json").exists()


@pytest.mark.slow
def test_ddp_two_gloo_processes_match_one_process(push_data, tmp_path):
    args = ["--data", str(push_data / "train"), "--max-steps", "4", "--batch-size", "4", "--lr", "3e-3",
            "--warmup-steps", "2", "--val-every", "4", "--checkpoint-every", "4", "--log-every", "1",
            "--val-fraction", "0.25", "--val-max-samples", "16", "--channels", "8,16", "--device", "cpu",
            "--no-progress", "--no-rerun", "--threads", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    one = subprocess.run([sys.executable, "-m", "warp_sdf.cli", "train", "dynamics", *args, "--out", str(tmp_path / "one")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          "-m", "warp_sdf.cli", "train", "dynamics", *args, "--out", str(tmp_path / "two")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = _curves(tmp_path / "one"), _curves(tmp_path / "two")
    assert len(a) == len(b) == 4
    la = np.array([float(r["train_loss"]) for r in a])
    lb = np.array([float(r["train_loss"]) for r in b])
    # the same global batches and the same mean gradient, summed in another order
    np.testing.assert_allclose(lb, la, rtol=1e-4)
    np.testing.assert_allclose(float(b[-1]["val_rmse_mm"]), float(a[-1]["val_rmse_mm"]), rtol=1e-4)
    assert ckpt.load_checkpoint(tmp_path / "two" / "last.pt").meta["world_size"] == 2


def test_bench_train_reports_phases(push_data, tmp_path):
    from warp_sdf.training.bench import bench_train

    res = bench_train(str(push_data / "train"), ["cpu"], batch_size=4, steps=2, warmup=1, channels=(8, 16))
    json.dumps(res, allow_nan=False)
    (r,) = res["results"]
    assert r["device"] == "cpu" and res["grid"]["shape"] == [48, 48]
    for k in ("read_ms", "render_ms", "step_ms", "serial_samples_per_s", "pipelined_samples_per_s"):
        assert r[k] > 0, k
    assert 0 < r["render_share"] < 1
    assert r["serial_samples_per_s"] == pytest.approx(4e3 / (r["read_ms"] + r["render_ms"] + r["step_ms"]))


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted(push_data, tmp_path):
    import signal
    import time

    cfg = _config(push_data, max_steps=12, val_every=6)
    train(DynamicsTask(), cfg, _opts(tmp_path / "full", rerun=False))
    args = ["train", "dynamics", "--data", cfg.data, "--max-steps", "12", "--batch-size", "4", "--lr", "3e-3",
            "--warmup-steps", "2", "--val-every", "6", "--checkpoint-every", "2", "--log-every", "1",
            "--val-fraction", "0.25", "--val-max-samples", "16", "--channels", "8,16", "--device", "cpu",
            "--no-progress", "--no-rerun", "--threads", "1"]
    run = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "warp_sdf.cli", *args, "--out", str(run)],
                         env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None:  # kill it a few steps in, wherever it is
            if (run / "curves.csv").exists() and len(_curves(run)) >= 5:
                break
            time.sleep(0.02)
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr.read()[-2000:]
    step = ckpt.load_checkpoint(run / "last.pt").meta["step"]  # the last complete checkpoint
    assert 2 <= step < 12
    train(DynamicsTask(), cfg, _opts(run, resume=True, rerun=False))
    a, b = _curves(tmp_path / "full"), _curves(run)
    assert [r["step"] for r in a] == [r["step"] for r in b] == [str(s) for s in range(1, 13)]
    for ra, rb in zip(a, b):
        assert (ra["train_loss"], ra["val_rmse_mm"]) == (rb["train_loss"], rb["val_rmse_mm"]), ra["step"]


def test_resume_accepts_a_field_added_since_at_its_default(tmp_path):
    """A run made before a config field existed resumes under that field's default, and only there."""
    from warp_sdf.training.hang import HangTrainConfig
    from warp_sdf.training.train import _check_same_config

    cfg = HangTrainConfig(data="d", model="pointcloud")
    stored = dataclasses.asdict(cfg)
    del stored["truncation"]  # the field did not exist when the run was made
    _check_same_config(tmp_path / "last.pt", stored, cfg)
    with pytest.raises(UsageError, match="another config.*truncation: 0.0 -> 0.02"):
        _check_same_config(tmp_path / "last.pt", stored, dataclasses.replace(cfg, model="sdf", truncation=0.02))


def test_validation_reads_its_pairs_once(push_data):
    """The held-out pairs are read at the first validation and kept: later validations decode no shard
    (they would thrash the cache the training order relies on) and give the same numbers."""
    task = DynamicsTask()
    task.setup(_config(push_data), "cpu", 0, 1)
    task.ds.cache_bytes = 0  # the dataset keeps only the shard in use: a second read of the pairs would decode
    model = task.build_model().eval()
    with torch.no_grad():
        first = task.validate(model)
        loads = dict(task.ds.load_counts)
        again = task.validate(model)
    assert first == again and first["val_rmse_mm"] > 0
    assert dict(task.ds.load_counts) == loads
    assert sum(len(r["scene"]) for r in task._val_cache) == len(task.val_pairs)
