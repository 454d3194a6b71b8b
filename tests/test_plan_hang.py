"""The hang planner: SE(3) optimisation against H_hang and H_coll, sampling, scenes from meshes, the CLI.

The optimiser runs against an analytic stand-in for H_hang (tests/planning_stubs.py) whose
optimum is known; the command line runs a tiny real checkpoint trained here on a tiny real
dataset (`warp-sdf datagen hang`, small preset), with the Newton drop test.
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from warp_sdf.errors import UsageError
from warp_sdf.planning import hang as ph
from warp_sdf.sim.tasks import HangTask

sys.path.insert(0, str(Path(__file__).parent))
from planning_stubs import HangTargetStub  # noqa: E402

SMALL = HangTask(grid_shape=(24, 24, 24))


@pytest.fixture(scope="module")
def scene():
    from warp_sdf import sim

    rng = np.random.default_rng(5)
    return ph.make_hang_scene(sim.sample_mug(rng), sim.sample_hook(rng), task=SMALL)


def _stub(scene, offset=(0.0, 0.055, 0.0)):
    """Success where the mug's centroid is ``offset`` from X's centre (beside the bar: collision-free)."""
    target = np.asarray(offset)  # centred coordinates: X's centre is the grid's centre
    return ph.HangModel(HangTargetStub(scene.centred_grid, target),
                        {"kind": "stub", "representation": "sdf", "h_threshold": float(np.log(2))}), target


def test_pose_parametrisation_is_a_rotation_about_the_start():
    q0 = torch.tensor([[0.0, 0.0, np.sin(0.3), np.cos(0.3)]], dtype=torch.float64)
    x = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, 0.4]], dtype=torch.float64)
    q = ph.pose_from_x(x, q0)
    assert torch.allclose(q[0, :3], x[0, :3])
    # about z: the angles add (0.6 + 0.4 = 1.0 rad)
    assert torch.allclose(q[0, 3:], torch.tensor([0.0, 0.0, np.sin(0.5), np.cos(0.5)], dtype=torch.float64))
    assert torch.allclose(ph.pose_from_x(torch.zeros(1, 6, dtype=torch.float64), q0)[0, 3:], q0[0])
    # smooth at w = 0 (no NaN gradient)
    w = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    ph.pose_from_x(w, q0).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_optimiser_finds_the_stub_optimum_off_the_hook(scene):
    model, target = _stub(scene)
    plan = ph.plan_hang(scene, model, ph.HangPlanConfig(restarts=6, seed=1, margin=0.15))
    assert plan.found and plan.verdict == "found" and plan.restart_found.sum() >= 2
    assert plan.h_hang <= model.h_threshold and plan.h_coll <= plan.coll_tol
    assert np.all(plan.pose[:3] >= scene.region[0] - 1e-6) and np.all(plan.pose[:3] <= scene.region[1] + 1e-6)
    assert abs(np.linalg.norm(plan.pose[3:]) - 1) < 1e-9
    # the stub's success zone: the mug centroid within 2 cm of the target (the body origin is near it)
    c = scene.region.mean(0)
    assert np.linalg.norm(plan.pose[:3] - (c + target)) < 0.03
    # every restart's values are reported, the chosen one is the most confident found one
    found = np.flatnonzero(plan.restart_found)
    assert plan.restart == found[np.argmin(plan.restart_h_hang[found])]
    assert plan.evaluations > 0 and len(plan.poses) == 6


def test_a_judge_chooses_among_the_found_restarts(scene):
    """With a judge, the plan is the found restart the judge rates best, whatever the optimised model
    prefers; the solve itself is the judge-free one."""
    model, target = _stub(scene)
    cfg = ph.HangPlanConfig(restarts=6, seed=1, margin=0.15)
    plain = ph.plan_hang(scene, model, cfg)
    found = np.flatnonzero(plain.restart_found)
    assert len(found) >= 2
    # a judge whose success zone is the found restart the model likes least
    worst = found[np.argmax(plain.restart_h_hang[found])]
    c = scene.region.mean(0)
    judge, _ = _stub(scene, offset=tuple(plain.poses[worst, :3] - c))
    judged = ph.plan_hang(scene, model, cfg, judge=judge)
    np.testing.assert_allclose(judged.poses, plain.poses)  # the same solve
    jh = ph.evaluate_poses(scene, judge, torch.as_tensor(plain.poses[found]))[0]
    assert judged.restart == found[np.argmin(jh)] and judged.restart != plain.restart
    assert judged.found and len(judged.judge_h_hang) == len(found) and "judge_h_hang" in judged.to_json()
    # nothing found: the judge has nothing to choose from and the verdict is the model's
    far, _ = _stub(scene, offset=(0.0, 0.5, 0.0))
    none = ph.plan_hang(scene, far, ph.HangPlanConfig(restarts=2, outer_iterations=2, inner_iterations=3), judge=judge)
    assert not none.found and none.judge_h_hang is None


def test_handle_starts_thread_the_bar_through_the_handle(scene, tmp_path):
    """Starts at the handle: the bar passes through the handle's loop (the data's by_handle test), the
    positions lie in X, the stream is seeded; the planner starts from them; a mesh mug is refused."""
    from warp_sdf import sim
    from warp_sdf.sim.scenes import handle_threaded

    rng = np.random.default_rng(11)
    for family in ("straight", "angled", "curved"):
        s = ph.make_hang_scene(sim.sample_mug(rng), sim.sample_hook(rng, family=family), task=SMALL)
        q = ph.handle_poses(np.random.default_rng(0), 64, s)
        assert q.shape == (64, 7) and np.allclose(np.linalg.norm(q[:, 3:], axis=1), 1)
        assert np.all((q[:, :3] >= s.region[0]) & (q[:, :3] <= s.region[1]))
        assert handle_threaded(s.mug, s.hook, q).mean() >= 0.95, family
        # uniform poses almost never thread it: the test above is not trivially true
        assert handle_threaded(s.mug, s.hook, ph.random_poses(np.random.default_rng(0), 64, s.region, s.grid)).mean() < 0.2
    np.testing.assert_array_equal(ph.handle_poses(np.random.default_rng(3), 8, scene),
                                  ph.handle_poses(np.random.default_rng(3), 8, scene))
    model, _ = _stub(scene)
    cfg = ph.HangPlanConfig(restarts=4, presample=16, seed=2, starts="handle", outer_iterations=1, inner_iterations=1)
    plan = ph.plan_hang(scene, model, cfg)
    assert handle_threaded(scene.mug, scene.hook, plan.initial_poses).mean() >= 0.75
    with pytest.raises(ValueError, match="starts must be one of"):
        ph.HangPlanConfig(starts="handles")
    mesh_scene = dataclasses.replace(scene, mug=scene.mug.mesh())
    with pytest.raises(UsageError, match="procedural mug and hook"):
        ph.handle_poses(np.random.default_rng(0), 4, mesh_scene)
    # auto: mixed starts with the handle preferred where the scene allows it, uniform (the same stream as
    # "uniform") for a mesh
    auto = dataclasses.replace(cfg, starts="auto")
    np.testing.assert_array_equal(ph.plan_hang(scene, model, auto).initial_poses,
                                  ph.plan_hang(scene, model, dataclasses.replace(cfg, starts="mixed")).initial_poses)
    uni = dataclasses.replace(cfg, starts="uniform")
    np.testing.assert_array_equal(ph.plan_hang(mesh_scene, model, auto).initial_poses,
                                  ph.plan_hang(mesh_scene, model, uni).initial_poses)
    # mixed: half the restarts from each kind of start
    mixed = ph.plan_hang(scene, model, dataclasses.replace(cfg, starts="mixed"))
    np.testing.assert_array_equal(handle_threaded(scene.mug, scene.hook, mixed.initial_poses[:2]), [True, True])
    # preferring the handle: of found restarts, one that threads it (the stub's zone is beside the bar: none does,
    # so the choice is the plain one)
    pref = ph.plan_hang(scene, model, dataclasses.replace(cfg, prefer_handle=True, outer_iterations=6, inner_iterations=6))
    plain = ph.plan_hang(scene, model, dataclasses.replace(cfg, outer_iterations=6, inner_iterations=6))
    assert pref.restart == plain.restart


def test_choice_prefers_a_found_restart_that_threads_the_handle():
    h = np.array([0.1, 0.3, 0.2, 0.05])
    c = np.zeros(4)
    inside = np.array([True, True, True, False])
    assert ph._choose(h, c, inside, 0.5, 1e-8)[0] == 0
    assert ph._choose(h, c, inside, 0.5, 1e-8, prefer=np.array([False, True, True, True]))[0] == 2
    assert ph._choose(h, c, inside, 0.5, 1e-8, prefer=np.array([False, False, False, True]))[0] == 0  # not found


def test_an_unreachable_target_is_infeasible_not_an_error(scene):
    model, _ = _stub(scene, offset=(0.0, 0.5, 0.0))  # outside X: never within 2 cm
    plan = ph.plan_hang(scene, model, ph.HangPlanConfig(restarts=2, outer_iterations=2, inner_iterations=3))
    assert not plan.found and plan.verdict == "infeasible" and plan.h_hang > model.h_threshold


def test_sampling_respects_its_budget_and_threshold(scene):
    model, _ = _stub(scene)
    s = ph.sample_hang(scene, model, budget=60, batch=20, kappa=10.0)  # loose kappa: accepted at once
    assert s.found and s.evaluations == 20 and s.h_hang <= 10.0 and s.h_coll <= s.coll_tol
    s2 = ph.sample_hang(scene, model, budget=45, batch=20, kappa=1e-9)  # never accepted
    assert not s2.found and s2.evaluations == 45


def test_point_cloud_models_sample(scene):
    """A point-cloud checkpoint's spec ("points") is recognised and scores float64 poses (sampling's)."""
    from warp_sdf.training.hang_models import build_hang_model

    net = build_hang_model("pointcloud", 0.16, point_feature=16, hidden=8)
    model = ph.HangModel(net, {"kind": "pointcloud", "representation": "points", "point_count": 32,
                               "h_threshold": float(np.log(2))})
    assert model.representation == "pointcloud"
    s = ph.sample_hang(scene, model, budget=8, batch=4, kappa=1e-9)
    assert s.evaluations == 8 and np.isfinite(s.h_hang) and np.isfinite(s.restart_h_hang).all()


def test_point_cloud_models_do_not_optimise(scene):
    model, _ = _stub(scene)
    model.representation = "pointcloud"
    with pytest.raises(UsageError, match="sampling"):
        ph.plan_hang(scene, model)


def test_mesh_scene_matches_the_procedural_hook(tmp_path):
    from warp_sdf import sim

    rng = np.random.default_rng(2)
    mug, hook = sim.sample_mug(rng), sim.sample_hook(rng)
    mug.mesh().export(tmp_path / "mug.stl")
    hook.mesh().export(tmp_path / "hook.obj")
    m = ph.load_mesh(tmp_path / "mug.stl", "mug")
    h = ph.load_mesh(tmp_path / "hook.obj", "hook")
    region = ph.mesh_pose_region(h)
    want = hook.pose_region()
    assert np.abs(region - want)[:, 1:].max() < 0.01  # the bar's box (marching-cube mesh: ~radius of error)
    sc = ph.make_hang_scene(m, h, task=SMALL)
    ref = ph.make_hang_scene(mug, hook, task=SMALL, region=region)
    assert torch.allclose(sc.sdf_hook, ref.sdf_hook, atol=1e-4) and torch.allclose(sc.sdf_mug, ref.sdf_mug, atol=1e-4)


def test_bad_meshes_and_regions_are_refused(tmp_path):
    from warp_sdf import sim

    with pytest.raises(UsageError, match="no such file"):
        ph.load_mesh(tmp_path / "none.obj", "mug")
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    with pytest.raises(UsageError, match="junk.obj"):
        ph.load_mesh(tmp_path / "junk.obj", "mug")
    (tmp_path / "empty.obj").write_text("")
    with pytest.raises(UsageError, match="empty.obj"):
        ph.load_mesh(tmp_path / "empty.obj", "mug")
    rng = np.random.default_rng(3)
    mug, hook = sim.sample_mug(rng), sim.sample_hook(rng)
    big = mug.mesh().copy()
    big.apply_scale(100.0)  # a mesh in centimetres
    with pytest.raises(UsageError, match="far larger"):
        ph.make_hang_scene(big, hook, task=SMALL)
    with pytest.raises(UsageError, match="pose region"):
        ph.make_hang_scene(mug, hook, task=SMALL, region=[[0, 0, 0], [0, 1, 1]])
    with pytest.raises(UsageError, match="bar towards"):
        ph.mesh_pose_region(mug.mesh().apply_translation([-0.5, 0, 0]))


# ---------------------------------------------------------------------------- the command line (real model)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny hang dataset with an eval split and a checkpoint trained 30 steps on it."""
    from warp_sdf.sim import datagen
    from warp_sdf.training.hang import HangTask as TrainTask
    from warp_sdf.training.hang import HangTrainConfig
    from warp_sdf.training.train import RunOptions, train

    root = tmp_path_factory.mktemp("hangplan")
    cfg = dataclasses.replace(datagen.hang_config("small"), splits={"train": 4, "test": 2, "eval": 2})
    datagen.generate("hang", cfg, 0, root / "data", workers=1, progress=False)
    tc = HangTrainConfig(data=str(root / "data"), max_steps=30, batch_size=8, lr=5e-3, warmup_steps=2, val_every=30,
                         checkpoint_every=30, log_every=5, val_max_samples=32, channels=(4, 8), hidden=8)
    train(TrainTask(), tc, RunOptions(out=str(root / "run"), device="cpu", progress=False, threads=1))
    return root / "data", root / "run" / "model.pt"


def _cli(argv):
    from warp_sdf.cli import main

    return main(argv)


def test_plan_hang_command_plans_checks_and_writes(tiny_run, tmp_path, capsys):
    data, ck = tiny_run
    out = tmp_path / "p.json"
    rc = _cli(["plan", "hang", "--data", str(data), "--split", "eval", "--index", "1", "--model", str(ck),
               "--restarts", "3", "--json", str(out), "--rerun", str(tmp_path / "p.rrd"), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "verdict:" in text and "drop test (Newton)" in text and "solved:" in text
    js = json.loads(out.read_text())
    assert js["plan"]["restarts"] == 3 and len(js["plan"]["pose"]) == 7 and js["plan_file"]["task"] == "hang"
    assert isinstance(js["solved"], bool) and js["solved"] == (js["plan"]["found"] and js["stable"])
    from warp_sdf import viz

    ents = {k.lstrip("/") for k in viz.read_recording(tmp_path / "p.rrd")}
    for name in ("plan/restarts_initial/world/mug", "plan/restarts_final/world/mug", "plan/plots/h_hang",
                 "simulated/world/mug_final", "simulated/plots/success"):
        assert name in ents, (name, sorted(ents))
    # the plan file it wrote re-checks with `warp-sdf check hang`
    (tmp_path / "plan.json").write_text(json.dumps(js["plan_file"]))
    assert _cli(["check", "hang", "--plan", str(tmp_path / "plan.json")]) == 0


def test_plan_hang_refusals(tiny_run, tmp_path, capsys):
    data, ck = tiny_run
    assert _cli(["plan", "hang", "--model", str(ck)]) == 2
    assert "give one scene" in capsys.readouterr().err
    assert _cli(["plan", "hang", "--seed", "1", "--data", str(data), "--model", str(ck)]) == 2
    assert "give one scene" in capsys.readouterr().err
    # a generated scene is on the paper's 48^3 grid: the tiny model (20^3) is refused, naming both
    assert _cli(["plan", "hang", "--seed", "1", "--model", str(ck), "--no-check"]) == 2
    err = capsys.readouterr().err
    assert "(20, 20, 20)" in err and "(48, 48, 48)" in err
    assert _cli(["plan", "hang", "--mug-mesh", str(tmp_path / "no.obj"), "--hook-mesh", str(tmp_path / "no.obj"),
                 "--model", str(ck)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert _cli(["plan", "hang", "--data", str(data), "--split", "eval", "--index", "9", "--model", str(ck)]) == 2
    assert "has 2 scenes" in capsys.readouterr().err
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert _cli(["plan", "hang", "--data", str(data), "--model", str(tmp_path / "bad.pt")]) == 2
    assert "bad.pt" in capsys.readouterr().err
    assert _cli(["plan", "hang", "--data", str(data), "--model", str(ck), "--device", "tpu"]) == 2
    assert "cpu, cuda or cuda:N" in capsys.readouterr().err
    assert _cli(["plan", "hang", "--data", str(data), "--model", str(ck), "--judge", str(ck), "--method", "sampling"]) == 2
    assert "--judge" in capsys.readouterr().err
    assert _cli(["plan", "hang", "--data", str(data), "--model", str(ck), "--judge", str(tmp_path / "bad.pt")]) == 2
    assert "bad.pt" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert _cli(["plan", "hang", "--data", str(data), "--model", str(ck), "--device", "cuda"]) == 2
        assert "no CUDA device" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_optimiser_on_cuda_matches_the_cpu(scene):
    """Rendering, H_hang and H_coll on the GPU, the solver's variables on the CPU: the same plan."""
    model, _ = _stub(scene)
    cuda_model, _ = _stub(scene)
    cuda_model.model.to("cuda")
    cuda_model.device = torch.device("cuda")
    cfg = ph.HangPlanConfig(restarts=6, presample=0, seed=3)
    a, b = ph.plan_hang(scene, model, cfg), ph.plan_hang(scene, cuda_model, cfg)
    assert a.found == b.found
    np.testing.assert_allclose(b.pose[:3], a.pose[:3], atol=2e-3)


@pytest.mark.slow
def test_eval_hang_plan_rows_summary_and_resume(tiny_run, tmp_path, capsys):
    data, ck = tiny_run
    out = tmp_path / "e.json"
    args = ["eval", "hang-plan", "--data", str(data), "--split", "eval", "--model", str(ck), "--restarts", "2",
            "--judge", str(ck), "--json", str(out), "--no-progress", "--report", str(tmp_path / "rep")]
    assert _cli(args + ["--scenes", "1"]) == 0
    rows = (Path(str(out) + ".scenes.jsonl")).read_text().splitlines()
    assert len(rows) == 1
    assert _cli(args) == 0  # resumes: scene 0 kept, scene 1 added
    rows = [json.loads(r) for r in Path(str(out) + ".scenes.jsonl").read_text().splitlines()]
    assert [r["index"] for r in rows] == [0, 1] and "already in" in capsys.readouterr().err
    s = json.loads(out.read_text())
    assert s["scenes"] == 2 and 0 <= s["solved_share"] <= 1 and s["settings"]["restarts"] == 2
    assert s["settings"]["judge"] == str(ck)
    assert "| row |" in (tmp_path / "rep" / "report.md").read_text()
    # other settings on the same file are refused
    assert _cli(args[:-2] + ["--presample", "10"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert _cli(args[:-2] + ["--method", "sampling"]) == 2  # a judge chooses among optimised restarts only
    assert "--judge" in capsys.readouterr().err


@pytest.mark.parametrize("name, file", [(None, "hang_plan.pt"), ("sdf", "hang_sdf.pt")])
def test_shipped_hang_checkpoint_ranks_a_hanging_pose_above_a_falling_one(name, file):
    """Each shipped H_hang on a stored success of the unseen-seed eval set (hang_eval_s1, scene 2, pose 0)."""
    from warp_sdf import sim
    from warp_sdf.training import checkpoint as ckpt

    m = ph.load_hang_model_for_planning(name)
    assert Path(m.path).name == file
    meta = ckpt.load_checkpoint(m.path, job="hang").meta
    for key in ("config", "dataset", "split", "source", "command", "machine", "model_spec"):
        assert key in meta, key
    assert Path(m.path).stat().st_size < 4_000_000 and m.spec["grid"]["shape"] == [48, 48, 48]
    mug = sim.MugShape(0.04326126850660123, 0.10335966074967526, 0.004805825367073998, 0.027464868841730664,
                       0.0043048387646507855, 1.690112642985815, -0.004695923490137048)
    hook = sim.HookShape("straight", 0.2918707897756917, 0.010565088570697646, 0.23221358393845873,
                         0.09637668876907313, 0.0032448465907140424, 0.31822969233620824)
    scene = ph.make_hang_scene(mug, hook)
    hangs = [0.08428552746772766, -0.009742672555148602, 0.2903122901916504, -0.6385756134986877, 0.7569652199745178,
             0.11034783720970154, -0.0839536115527153]
    beside = list(hangs)
    beside[1] += 0.1  # 10 cm to the side of the bar, in free air: it falls
    h, c = ph.evaluate_poses(scene, m, torch.tensor([hangs, beside], dtype=torch.float64))
    p = np.exp(-h)
    assert p[0] > 0.8 and p[1] < 0.3 and p[0] > p[1], p


@pytest.mark.slow
def test_a_foreign_mug_mesh_is_planned_and_dropped(tmp_path, capsys):
    """A mug mesh from outside the procedural family (examples/foreign_mug.py) on a hook mesh, the shipped model."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "examples"))
    import foreign_mug

    foreign_mug.main(str(tmp_path))
    out = tmp_path / "plan.json"
    assert _cli(["plan", "hang", "--mug-mesh", str(tmp_path / "mug.obj"), "--hook-mesh", str(tmp_path / "hook.stl"),
                 "--restarts", "6", "--presample", "100", "--json", str(out), "--quiet"]) == 0
    js = json.loads(out.read_text())
    # the planner's own claim holds at its pose; the drop test's verdict is a measurement, reported
    assert js["plan"]["found"] and js["plan"]["h_coll"] <= js["plan"]["coll_tol"], js["plan"]
    assert all(isinstance(js[k], bool) for k in ("collision_free", "stable", "by_handle", "solved"))
    assert js["by_handle"] is False  # not computed for a mesh mug (sim.handle_threaded needs a MugShape)
    assert js["scene"]["mug"] == {"mesh": str((tmp_path / "mug.obj").resolve())}
    assert "drop test (Newton)" in capsys.readouterr().out


@pytest.mark.slow
def test_bench_plan_covers_hanging(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert _cli(["bench", "plan", "--task", "hang", "--scenes", "1", "--json", str(out)]) == 0
    js = json.loads(out.read_text())
    row = js["results"][0]["rows"][0]
    assert js["benchmark"] == "plan hang" and row["problems"] == 20 and row["wall_s"] > 0
    assert js["results"][0]["starts"] == "auto"  # the commands' default
    assert row["network_forward_s"] + row["backward_s"] <= row["wall_s"] and row["network_samples"] > 400
    assert "presampled" in capsys.readouterr().out


def test_bench_plan_refuses_push_choices_for_hanging(tmp_path, capsys):
    """--select / --shoot choose among push plans: bench plan --task hang refuses them before planning."""
    out = tmp_path / "b.json"
    assert _cli(["bench", "plan", "--task", "hang", "--select", "rollout", "--json", str(out)]) == 2
    capsys.readouterr()
    assert _cli(["bench", "plan", "--task", "hang", "--shoot", "4", "--json", str(out)]) == 2
    assert "--task push" in capsys.readouterr().err and not out.exists()
    capsys.readouterr()
    assert _cli(["bench", "plan", "--task", "push", "--starts", "mixed", "--json", str(out)]) == 2
    assert "--task hang" in capsys.readouterr().err and not out.exists()
    assert _cli(["bench", "plan", "--task", "push", "--select", "violation", "--shoot", "5", "--json", str(out)]) == 2
    assert "--select rollout" in capsys.readouterr().err and not out.exists()


def test_mined_restarts_train_a_finetuned_model(tiny_run, tmp_path, capsys):
    """eval hang-plan --check-restarts drop-tests every restart; train hang --mined adds those labelled
    poses on the same scenes' SDFs, --init starts from a checkpoint; both recorded in the checkpoint."""
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training.hang import MixedHangSamples, open_hang_dataset, read_mined

    data, ck = tiny_run

    def evaluate(name, split="train", extra=("--check-restarts",)):
        return _cli(["eval", "hang-plan", "--data", str(data), "--split", split, "--model", str(ck), "--restarts", "3",
                     "--presample", "12", "--json", str(tmp_path / name), "--no-progress", "--scenes", "2", *extra])

    def train(name, *extra):
        return _cli(["train", "hang", "--data", str(data), "--out", str(tmp_path / name), "--max-steps", "4",
                     "--batch-size", "8", "--val-every", "4", "--checkpoint-every", "4", "--val-max-samples", "16",
                     "--no-progress", "--no-rerun", *extra])

    assert evaluate("m.json") == 0
    assert "found restarts hang" in capsys.readouterr().out
    rows_path = tmp_path / "m.json.scenes.jsonl"
    rows = [json.loads(r) for r in rows_path.read_text().splitlines()]
    assert len(rows) == 2
    for r in rows:
        e = r["restarts"]
        assert len(e["poses"]) == 3 and all(len(e[k]) == 3 for k in ("success", "collision_free", "by_handle", "found"))
        # the chosen pose's verdict is its restart's drop test
        chosen = int(np.argmin([np.linalg.norm(np.subtract(p, r["pose"])) for p in e["poses"]]))
        assert e["success"][chosen] == r["stable"] and e["collision_free"][chosen] == r["collision_free"]
    s = json.loads((tmp_path / "m.json").read_text())
    assert s["restarts_checked"] == 6 and 0 <= s["oracle_share"] <= 1 and 0 <= s["found_restart_success_share"] <= 1

    ds = open_hang_dataset(data)
    mined = read_mined([rows_path], ds)
    assert len(mined["row"]) == 6 and sorted(set(mined["row"].tolist())) == [0, 1]
    mix = MixedHangSamples(ds.hang_samples("train"), mined, repeat=2)
    n = len(ds.hang_samples("train"))
    assert len(mix) == n + 12 and sorted(mix.shard_block_permutation(np.random.default_rng(0))) == list(range(n + 12))
    b = mix.read([n + 4, 0, n + 10])  # mined pose 4 (scene row 1), a base sample, mined pose 4 again
    scene1 = ph.hang_scene_from_dataset(ds, "train", 1)
    np.testing.assert_array_equal(b["sdf_mug"][0], scene1.sdf_mug.numpy())
    np.testing.assert_array_equal(b["sdf_hook"][2], scene1.sdf_hook.numpy())
    np.testing.assert_allclose(b["mug_pose"][0], rows[1]["restarts"]["poses"][1], rtol=1e-6)
    assert b["success"][0] == rows[1]["restarts"]["success"][1] and b["pose_index"][0] == -1
    np.testing.assert_array_equal(b["mug_pose"][1], ds.hang_samples("train").read([0])["mug_pose"][0])

    spec = ["--channels", "4,8", "--hidden", "8"]
    assert train("ft", *spec, "--mined", str(rows_path), "--mined-repeat", "2", "--init", str(ck)) == 0
    meta = ckpt.load_checkpoint(tmp_path / "ft" / "model.pt", job="hang").meta
    assert meta["mined"]["poses"] == 6 and meta["mined"]["repeat"] == 2
    assert meta["mined"]["files"][0]["sha256"] and meta["init"]["path"] == str(Path(ck).resolve())
    assert meta["split"]["train_samples"] == n + 12
    # refused: an --init of another model; rows of another split; rows without the drop tests
    assert train("x", "--channels", "4,4", "--hidden", "8", "--init", str(ck)) == 2
    assert "--init" in capsys.readouterr().err
    assert evaluate("e.json", split="eval") == 0
    assert train("y", *spec, "--mined", str(tmp_path / "e.json.scenes.jsonl")) == 2
    assert "train split" in capsys.readouterr().err
    assert evaluate("p.json", extra=()) == 0
    assert train("z", *spec, "--mined", str(tmp_path / "p.json.scenes.jsonl")) == 2
    assert "--check-restarts" in capsys.readouterr().err
    assert evaluate("s.json", extra=("--check-restarts", "--method", "sampling")) == 2
    assert "--check-restarts" in capsys.readouterr().err
