"""`warp-sdf plan push` and `warp-sdf demo` as a user runs them: bad scenes refused in one
line, the trained-checkpoint adapter, the demo's short form end to end (shipped model,
Newton check, recording, PNG)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import warp_sdf as ws
from warp_sdf import cli
from warp_sdf.demo import DEMO_SCENE, demo_scene


def _scene_file(tmp_path, **changes):
    raw = json.loads(json.dumps(DEMO_SCENE))
    raw.update(changes)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(raw))
    return p


@pytest.mark.parametrize(
    "changes, text",
    [
        ({"pusher_xy0": DEMO_SCENE["object_pose0"][:2]}, "the pusher starts inside the object"),
        ({"goal": {"center": [0.1, -0.1], "half_extent": 0.02}}, "smaller than the object"),
        ({"object_pose0": [0.29, 0.0, 0.0]}, "off the table"),
    ],
)
def test_bad_scenes_are_refused_in_one_line(tmp_path, capsys, changes, text):
    assert cli.main(["plan", "push", "--scene", str(_scene_file(tmp_path, **changes))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0], err


def test_malformed_scene_json_is_refused(tmp_path, capsys):
    p = tmp_path / "scene.json"
    p.write_text('{"shape": ')
    assert cli.main(["plan", "push", "--scene", str(p)]) == 2
    assert "JSON" in capsys.readouterr().err


def test_scene_and_seed_together_are_refused(tmp_path, capsys):
    assert cli.main(["plan", "push", "--scene", str(_scene_file(tmp_path)), "--seed", "1"]) == 2
    assert "not both" in capsys.readouterr().err


def test_a_baseline_checkpoint_is_refused_for_planning(tmp_path):
    from warp_sdf.errors import UsageError
    from warp_sdf.planning.models import load_push_dynamics
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training.models import build_dynamics_model

    m = build_dynamics_model("occupancy", (-0.35, -0.35), (0.35, 0.35), (16, 16), history=1, channels=(4, 8))
    spec = {"kind": "occupancy", "history": 1, "channels": [4, 8], "point_count": 128, "point_feature": 256,
            "representation": "occupancy", "grid": {"lo": [-0.35, -0.35], "hi": [0.35, 0.35], "shape": [16, 16]}}
    path = tmp_path / "occ.pt"
    ckpt.save_checkpoint(path, {"job": "dynamics", "model_spec": spec}, m.state_dict())
    with pytest.raises(UsageError, match="occupancy"):
        load_push_dynamics(str(path))


def test_a_rigid_checkpoint_plans(tmp_path):
    """F_rigid is an SDF model: the planner loads it, and H_F's gradient reaches the object's and the
    pusher's SDFs through the pose head and the transform."""
    from warp_sdf.planning.models import load_push_dynamics
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training.models import build_dynamics_model

    grid = {"lo": [-0.35, -0.35], "hi": [0.35, 0.35], "shape": [24, 24]}
    m = build_dynamics_model("rigid", grid["lo"], grid["hi"], grid["shape"], history=1, channels=(4, 8))
    torch.manual_seed(0)
    with torch.no_grad():  # a trained-like head (the untrained one is the identity, constant in the inputs)
        m.head[-1].weight.normal_(0.0, 0.1)
        m.head[-1].bias.copy_(torch.tensor([0.5, 0.0, 0.3]))
    spec = {"kind": "rigid", "history": 1, "channels": [4, 8], "point_count": 128, "point_feature": 256,
            "representation": "sdf", "grid": grid}
    path = tmp_path / "rigid.pt"
    ckpt.save_checkpoint(path, {"job": "dynamics", "model_spec": spec}, m.state_dict())
    dyn = load_push_dynamics(str(path))
    g = dyn.grid
    obj = ws.transform(ws.sdf_box(g, (0.05, 0.04)), g, torch.tensor([[0.0, 0.0, 0.2]])).requires_grad_(True)
    pus = ws.transform(ws.sdf_sphere(g, radius=0.02), g, torch.tensor([[-0.08, 0.0, 0.0], [-0.06, 0.0, 0.0]]))
    p0, p1 = pus[:1].clone().requires_grad_(True), pus[1:].clone().requires_grad_(True)
    pred = dyn(obj, p0, p1)
    assert pred.shape == obj.shape and (pred - obj).abs().max() > 1e-3
    pred.square().sum().backward()
    for t in (obj, p0, p1):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


@pytest.mark.parametrize("name", [None, "flow", "direct", "plan", "direct_plan", "rigid", "rigid_pose", "flow_bw"])
def test_shipped_model_as_planner_dynamics(name):
    """Every shipped dynamics model (None: the planner's default) as the planner calls it: the adapter feeds
    the trained network the planner's (B, H, W) SDFs, an object far from the pusher stays where it is
    (within the model's error), and gradients reach the inputs."""
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.models import SHIPPED_DYNAMICS

    assert name is None or name in SHIPPED_DYNAMICS
    dyn = load_model(name)
    g = dyn.grid
    obj = ws.transform(ws.sdf_box(g, (0.04, 0.03)), g, torch.tensor([[0.05, 0.0, 0.3]]))
    # the pusher 5 cm clear of the block, as in the data (F direct is lost with a pusher 25 cm away: 58 mm RMS)
    pus = ws.transform(ws.sdf_sphere(g, radius=0.015), g, torch.tensor([[0.05, 0.12, 0.0], [0.055, 0.12, 0.0]]))
    phi1 = obj.clone().requires_grad_(True)
    pred = dyn(phi1, pus[:1], pus[1:])
    assert pred.shape == obj.shape
    rms = (pred - obj).square().mean().sqrt().item()
    # no contact: the object stays (within the no-contact error: the 70 x 70 F direct redraws it, 6 mm RMS on X_h)
    assert rms < (8e-3 if name == "direct_plan" else 3e-3), (name, rms)
    pred.sum().backward()
    assert phi1.grad is not None and torch.isfinite(phi1.grad).all()
    assert 0.5e-3 <= dyn.tolerance <= 3e-3


@pytest.mark.slow
def test_demo_quick_form_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "coverage:" in text and "verdict:" in text
    for name in ("demo.rrd", "demo.png", "demo.json", "scene.json"):
        assert (out / name).stat().st_size > 0, name
    res = json.loads((out / "demo.json").read_text())
    assert 0.0 <= res["coverage"] <= 1.0
    assert res["plan"]["task"] == "push" and len(res["plan"]["pusher_xy"]) == 16
    # the plan file re-executes identically in the plan checker
    from warp_sdf.sim import check

    again = check.check_push_plan(demo_scene().check_dict(), np.asarray(res["plan"]["pusher_xy"]),
                                  pusher_xy0=np.asarray(res["plan"]["pusher_xy0"]), dt=res["plan"]["dt"])
    assert again.coverage == pytest.approx(res["coverage"], abs=1e-6)
    from warp_sdf import viz

    entities = {k.lstrip("/") for k in viz.read_recording(out / "demo.rrd")}
    for name in ("optimiser/best_violation", "optimiser/pusher_path", "plan/world/object", "simulated/world/object",
                 "simulated/plots/coverage"):
        assert name in entities, (name, sorted(entities))


@pytest.mark.slow
def test_eval_push_plan_writes_rows_and_resumes(tmp_path, capsys):
    """One real scene (shipped model, one push phase at most), then the same command again: nothing
    is re-planned; other settings on the same file are refused."""
    out = tmp_path / "ev.json"
    base = ["eval", "push-plan", "--scenes", "1", "--seed", "3", "--shape", "box", "--max-pushes", "1",
            "--json", str(out), "--no-progress"]
    assert cli.main(base + ["--report", str(tmp_path / "rep")]) == 0
    rows = (tmp_path / "ev.json.scenes.jsonl").read_text().splitlines()
    assert len(rows) == 1
    row = json.loads(rows[0])
    assert 0.0 <= row["coverage"] <= 1.0 and row["verdict"] in ("solved", "infeasible")
    from warp_sdf.sim.storage import source_revision

    assert row["source"] == source_revision()  # the commit that made the row
    assert [c["pushes"] for c in row["candidates"]] == [1] and len(row["candidates"][0]["pusher_xy"]) == 4
    from warp_sdf.sim.check import newton_probe

    assert row["newton_probe"] == newton_probe()  # the process's Newton fingerprint, the same here
    summary = json.loads(out.read_text())
    # the rows' Newton is the reference's (docs/results.md's checks): no warning
    assert summary["newton_probes"] == [row["newton_probe"]] and summary["newton_matches_reference"] is True
    assert "warning" not in capsys.readouterr().err
    assert summary["scenes"] == 1 and summary["by_kind"]["box"]["scenes"] == 1
    # the kept candidates let the node-choice study score the scene without replanning
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "push_selection_study.py"
    spec = importlib.util.spec_from_file_location("push_selection_study", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    rows_path = tmp_path / "ev.json.scenes.jsonl"
    assert study.main(["--rows", str(rows_path), "--from-rows", "--out", str(tmp_path / "st.jsonl")]) == 0
    st = json.loads((tmp_path / "st.jsonl").read_text())
    assert st["chosen"]["coverage"] == row["coverage"] and [n["pushes"] for n in st["nodes"]] == [1]
    if st["nodes"][0]["best"] is not None and st["nodes"][0]["best"]["restart"] == st["chosen"]["restart"]:
        assert st["rerun_gap"] <= 0.05
    assert study.main(["--rows", str(rows_path), "--out", str(tmp_path / "st.jsonl"), "--analyse"]) == 0
    # the drift study executes the chosen path in the model as the planner's rollout choice did: the same coverage
    spec = importlib.util.spec_from_file_location("push_drift_study", path.parent / "push_drift_study.py")
    drift = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(drift)
    assert drift.main(["--rows", str(rows_path), "--out", str(tmp_path / "drift.jsonl")]) == 0
    d = json.loads((tmp_path / "drift.jsonl").read_text())
    assert d["coverage_newton"] == row["coverage"] and d["key"] == row["key"]
    if row["rollout_coverage"] is not None:
        assert d["coverage_model"] == pytest.approx(row["rollout_coverage"], abs=0.02)
    assert d["planned_mm"] == pytest.approx(1000 * float(np.hypot(*np.subtract(row["predicted_final_pose"][:2],
                                                                               row["simulated_final_pose"][:2]))))
    with pytest.raises(SystemExit):  # the rows' rule is the rollout choice already: nothing to re-choose
        drift.main(["--rows", str(rows_path), "--out", str(tmp_path / "drift2.jsonl"), "--rechoose"])
    assert (tmp_path / "rep" / "report.md").exists() and (tmp_path / "rep" / "coverage_boxplot.png").exists()
    capsys.readouterr()
    assert cli.main(base) == 0  # resumes: the scene is already there
    assert len((tmp_path / "ev.json.scenes.jsonl").read_text().splitlines()) == 1
    assert "1 scene(s) already in" in capsys.readouterr().err
    assert cli.main(base[:-1] + ["--no-collision", "--no-progress"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_eval_push_plan_device(tmp_path, capsys):
    """`--device cuda` without a GPU is refused in one line before any scene runs; a CUDA run's settings
    name the device (its rows never resume a CPU run's), a CPU run's settings stay as they were."""
    import argparse

    from warp_sdf.planning.evaluate import _settings

    if not torch.cuda.is_available():
        assert cli.main(["eval", "push-plan", "--scenes", "1", "--seed", "3", "--json", str(tmp_path / "e.json"),
                         "--device", "cuda", "--no-progress"]) == 2
        assert "no CUDA device" in capsys.readouterr().err
        assert not (tmp_path / "e.json.scenes.jsonl").exists()
    assert cli.main(["eval", "push-plan", "--scenes", "1", "--seed", "3", "--json", str(tmp_path / "t.json"),
                     "--threads", "0", "--no-progress"]) == 2
    assert "--threads must be at least 1" in capsys.readouterr().err and not (tmp_path / "t.json.scenes.jsonl").exists()
    args = argparse.Namespace(seed=3, shape="box", model=None, no_collision=False, no_contact=False, max_pushes=2,
                              device="cpu")
    assert "device" not in _settings(args)
    args.device = "cuda:0"
    assert _settings(args)["device"] == "cuda:0"


def test_shoot_needs_rollout_selection(tmp_path, capsys):
    """--shoot improves the restarts the model's rollout ranks: with --select violation (the paper's rule) it is
    refused in one line (plan and eval), before any planning; without --shoot it follows --select."""
    import argparse

    from warp_sdf.planning.commands import DEFAULT_SHOOT, plan_choice

    assert cli.main(["plan", "push", "--seed", "1", "--select", "violation", "--shoot", "5", "--quiet"]) == 2
    assert "--select rollout" in capsys.readouterr().err
    assert cli.main(["eval", "push-plan", "--scenes", "1", "--seed", "3", "--json", str(tmp_path / "e.json"),
                     "--select", "violation", "--shoot", "5", "--no-progress"]) == 2
    assert "--select rollout" in capsys.readouterr().err
    assert not (tmp_path / "e.json.scenes.jsonl").exists()
    assert plan_choice(argparse.Namespace(select=None, shoot=None)) == ("rollout", DEFAULT_SHOOT) and DEFAULT_SHOOT > 0
    assert plan_choice(argparse.Namespace(select="violation", shoot=None)) == ("violation", 0)
    assert plan_choice(argparse.Namespace(select=None, shoot=0)) == ("rollout", 0)


def test_judge_needs_rollout_selection_and_joins_the_settings(tmp_path, capsys):
    """--judge: refused with the paper's rule (plan and eval) before any planning; in an evaluation's settings
    only when given (earlier rows keep resuming) and named in its description."""
    assert cli.main(["plan", "push", "--seed", "1", "--select", "violation", "--judge", "rigid", "--quiet"]) == 2
    assert "--select rollout" in capsys.readouterr().err
    assert cli.main(["eval", "push-plan", "--scenes", "1", "--seed", "3", "--json", str(tmp_path / "e.json"),
                     "--select", "violation", "--judge", "rigid", "--no-progress"]) == 2
    assert "--select rollout" in capsys.readouterr().err
    assert not (tmp_path / "e.json.scenes.jsonl").exists()
    import argparse

    from warp_sdf.planning.evaluate import _label, _settings, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p, "push-plan")
    base = ["--scenes", "1", "--seed", "3", "--json", "x.json"]
    assert "judge" not in _settings(p.parse_args(base))
    st = _settings(p.parse_args(base + ["--judge", "rigid_pose"]))
    assert st["judge"] == "rigid_pose" and "judge rigid_pose" in _label({"settings": st})


def test_outer_iterations_reach_the_main_solver_and_the_settings(tmp_path, capsys):
    """--outer-iterations N: the main solver's (only: the homotopy's and the prefix check's stay), in an
    evaluation's settings only when given (earlier rows keep resuming; rows of another N are refused) and named in
    its label; below 1 refused in one line (plan and eval) before any planning."""
    import argparse

    from warp_sdf.planning.commands import add_arguments, config_from_args, load_model
    from warp_sdf.planning.evaluate import _label, _settings, scene_config
    from warp_sdf.planning.evaluate import add_arguments as add_eval_arguments
    from warp_sdf.planning.push import PushConfig

    assert cli.main(["plan", "push", "--seed", "1", "--outer-iterations", "0", "--quiet"]) == 2
    assert "--outer-iterations must be at least 1" in capsys.readouterr().err
    assert cli.main(["eval", "push-plan", "--scenes", "1", "--seed", "3", "--json", str(tmp_path / "e.json"),
                     "--outer-iterations", "0", "--no-progress"]) == 2
    assert "--outer-iterations must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "e.json.scenes.jsonl").exists()
    base = PushConfig()
    parser = argparse.ArgumentParser()
    add_arguments(parser, "push")
    dyn = load_model("rigid_pose")
    cfg = config_from_args(parser.parse_args(["--seed", "3", "--outer-iterations", "16"]), dyn)
    assert cfg.solver.outer_iterations == 16 and base.solver.outer_iterations != 16
    assert cfg.place_solver == base.place_solver and cfg.prefix_solver == base.prefix_solver
    assert cfg.solver.inner_iterations == base.solver.inner_iterations
    assert config_from_args(parser.parse_args(["--seed", "3"]), dyn).solver == base.solver
    p = argparse.ArgumentParser()
    add_eval_arguments(p, "push-plan")
    argv = ["--scenes", "1", "--seed", "3", "--json", "x.json", "--select", "violation"]
    assert "outer_iterations" not in _settings(p.parse_args(argv))
    st = _settings(p.parse_args(argv + ["--outer-iterations", "16"]))
    assert st["outer_iterations"] == 16 and "16 outer iterations" in _label({"settings": st})
    assert scene_config(st, dyn).solver.outer_iterations == 16


def test_commands_default_to_the_measured_best_planner():
    """The push commands plan with F_rigid (step supervised), the rollout choice and shooting (docs/results.md, Fig. 3); an
    evaluation's settings name the resolved model, so a run of the earlier default ("default", the planning
    F_flow) never resumes under today's; the paper's planner is one flag pair away and records as before."""
    import argparse

    from warp_sdf.planning.commands import add_arguments, config_from_args, default_model, load_model
    from warp_sdf.planning.evaluate import _settings

    assert default_model() == "rigid_pose"
    parser = argparse.ArgumentParser()
    add_arguments(parser, "push")
    args = parser.parse_args(["--seed", "3"])
    cfg = config_from_args(args, load_model(args.model))
    assert cfg.select == "rollout" and cfg.shoot_iterations == 30
    paper = parser.parse_args(["--seed", "3", "--model", "plan", "--select", "violation"])
    cfg = config_from_args(paper, load_model(paper.model))
    assert cfg.select == "violation" and cfg.shoot_iterations == 0
    ev = dict(seed=3, shape="box", no_collision=False, no_contact=False, max_pushes=2, device="cpu")
    st = _settings(argparse.Namespace(model=None, select=None, shoot=None, **ev))
    assert st["model"] == "rigid_pose" and st["select"] == "rollout" and st["shoot"] == 30
    st = _settings(argparse.Namespace(model="plan", select="violation", shoot=None, **ev))
    assert st == {"seed": 3, "shape": "box", "model": "plan", "use_collision": True, "use_contact": True,
                  "max_pushes": 2}


def test_eval_push_plan_resumes_rows_of_the_earlier_default(tmp_path, capsys):
    """Rows whose settings say "model": "default" (the planning F_flow with the paper's rule, the default before
    F_rigid) resume `--model plan --select violation`, nothing planned again; today's default refuses them."""
    from pathlib import Path

    row = Path(__file__).resolve().parents[1] / "docs" / "fig3" / "flow_box.json.scenes.jsonl"
    first = row.read_text().splitlines()[0]
    assert json.loads(first)["settings"]["model"] == "default"
    out = tmp_path / "ev.json"
    (tmp_path / "ev.json.scenes.jsonl").write_text(first + "\n")
    base = ["eval", "push-plan", "--scenes", "1", "--seed", "50", "--shape", "box", "--json", str(out), "--no-progress"]
    assert cli.main(base + ["--model", "plan", "--select", "violation"]) == 0
    assert "1 scene(s) already in" in capsys.readouterr().err
    assert json.loads(out.read_text())["scenes"] == 1
    assert len((tmp_path / "ev.json.scenes.jsonl").read_text().splitlines()) == 1
    assert cli.main(base) == 2
    assert "other settings" in capsys.readouterr().err


def test_report_breaks_coverage_down_by_pushes_and_misses(tmp_path):
    """The summary and the report say how one- and two-push plans did and whose the misses are."""
    from warp_sdf.planning.evaluate import breakdown, summarise, write_report

    def row(i, cov, pushes, rollout):
        return {"index": i, "kind": "box", "coverage": cov, "push_phases": pushes, "rollout_coverage": rollout,
                "solved": False, "plan_seconds": 1.0, "seconds": 2.0}

    rows = [row(0, 1.0, 1, 1.0), row(1, 0.2, 2, 1.0), row(2, 0.5, 2, 0.1), row(3, 0.95, 2, 0.97),
            row(4, 0.0, 1, None)]
    b = breakdown(rows)
    assert b["by_pushes"]["1"] == {"scenes": 2, "median": 0.5, "mean": 0.5}
    assert b["by_pushes"]["2"]["scenes"] == 3 and abs(b["by_pushes"]["2"]["median"] - 0.5) < 1e-12
    # misses: scenes 1, 2, 4; scene 4's row has no model execution; of 1 and 2 the model put scene 1 in the goal
    assert (b["misses"], b["misses_judged"], b["misses_model"]) == (3, 2, 1)
    settings = {"seed": 1, "shape": "box", "model": "rigid", "use_collision": True, "use_contact": True,
                "max_pushes": 2, "select": "rollout", "shoot": 30}
    s = summarise(rows, settings, "rigid model x.pt")
    assert s["misses_model"] == 1
    assert "newton_probes" not in s  # rows before the probe: no verdict on their Newton
    from warp_sdf.sim.check import NEWTON_PROBE_REFERENCE

    probed = [dict(r, newton_probe=list(NEWTON_PROBE_REFERENCE)) for r in rows]
    assert summarise(probed, settings, "m")["newton_matches_reference"] is True
    probed[2]["newton_probe"] = [0.0526434, -0.0065305, -0.3039]  # one process whose Newton turned the probe less
    s2 = summarise(probed, settings, "m")
    assert s2["newton_matches_reference"] is False and len(s2["newton_probes"]) == 2
    md = write_report([s], [rows], tmp_path / "rep").read_text()
    assert "| 3 of 5 | 1 of 2 |" in md and "| 2, 50.0 %, 50.0 % |" in md


@pytest.mark.parametrize("flags, text", [(["--prefer-fewer", "1.5"], "in [0, 1]"),
                                         (["--select", "violation", "--prefer-fewer", "0.9"], "--select rollout")])
def test_prefer_fewer_is_checked(tmp_path, capsys, flags, text):
    """--prefer-fewer is a coverage, and only means something with the rollout choice: refused in one line."""
    assert cli.main(["plan", "push", "--seed", "1", "--no-check", "--quiet"] + flags) == 2
    assert text in capsys.readouterr().err


def test_finished_rows_of_an_unfinished_evaluation(tmp_path):
    """finished_rows (fig3_report, the drift study): the settings of the newest row and each scene's last row,
    a scene whose last row ran out of memory left out (not a result), a cut last line skipped; an empty file has none."""
    from warp_sdf.planning._runner import settings_key
    from warp_sdf.planning.evaluate import finished_rows

    st = {"seed": 50, "shape": "box", "model": "flow", "use_collision": True, "use_contact": True, "max_pushes": 2}
    key = settings_key(st)
    rows = [{"index": 0, "coverage": 0.5}, {"index": 1, "coverage": 0.0, "error": "OutOfMemoryError: CUDA out of memory."},
            {"index": 0, "coverage": 1.0}, {"index": 2, "coverage": 0.0, "error": "ValueError: bad scene"}]
    path = tmp_path / "ev.json.scenes.jsonl"
    path.write_text("".join(json.dumps(dict(r, key=key, settings=st)) + "\n" for r in rows) + '{"index": 3, "cov')
    settings, done = finished_rows(path)
    assert settings == st and sorted(done) == [0, 2] and done[0]["coverage"] == 1.0
    (tmp_path / "empty.jsonl").write_text("")
    assert finished_rows(tmp_path / "empty.jsonl") == (None, {})


def test_fig3_report_takes_one_newtons_coverages(tmp_path, capsys):
    """fig3_report --recheck: a row checked in the reference's Newton keeps its coverage, a row checked elsewhere
    takes its re-execution's, and a row with neither (or a re-execution of another row of the scene) is refused by
    scene, so a report never mixes two machines' checks."""
    import importlib.util

    from warp_sdf.planning._runner import settings_key
    from warp_sdf.sim.check import NEWTON_PROBE_REFERENCE

    spec = importlib.util.spec_from_file_location(
        "fig3_report", Path(__file__).resolve().parents[1] / "scripts" / "fig3_report.py")
    rep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rep)
    st = {"seed": 53, "shape": "box", "model": "flow", "use_collision": True, "use_contact": True, "max_pushes": 2}

    def row(i, cov, probe=None):
        return {"index": i, "kind": "box", "coverage": cov, "push_phases": 1, "solved": True, "plan_seconds": 1.0,
                "seconds": 1.0, **({"newton_probe": list(probe)} if probe else {})}
    rows = [row(0, 0.9, NEWTON_PROBE_REFERENCE), row(1, 0.4), row(2, 0.5, [0.05, 0.0, -0.3])]
    path = tmp_path / "ev.json.scenes.jsonl"
    path.write_text("".join(json.dumps(dict(r, key=settings_key(st), settings=st)) + "\n" for r in rows))
    again = tmp_path / "recheck"
    again.mkdir()
    (again / "ev.jsonl").write_text(json.dumps({"index": 1, "coverage_row": 0.4, "coverage_here": 1.0,
                                                "pose_here": [0, 0, 0]}) + "\n")
    assert rep.main([str(tmp_path / "rep"), str(path), "--recheck", str(again)]) == 1
    assert "scenes [2] were checked in another Newton" in capsys.readouterr().err
    with (again / "ev.jsonl").open("a") as f:
        f.write(json.dumps({"index": 2, "coverage_row": 0.7, "coverage_here": 0.0, "pose_here": [0, 0, 0]}) + "\n")
    assert rep.main([str(tmp_path / "rep"), str(path), "--recheck", str(again)]) == 1  # another row's re-execution
    with (again / "ev.jsonl").open("a") as f:
        f.write(json.dumps({"index": 2, "coverage_row": 0.5, "coverage_here": 0.2, "pose_here": [0, 0, 0]}) + "\n")
    assert rep.main([str(tmp_path / "rep"), str(path), "--recheck", str(again)]) == 0
    assert "median 90.0 %" in capsys.readouterr().out  # 0.9 kept, 0.4 -> 1.0, 0.5 -> 0.2
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "one Newton's" in md and "| 3 | 90.0 % | 70.0 % |" in md


def test_resume_runs_out_of_memory_scenes_again(tmp_path):
    """A scene whose last row is an out-of-memory failure (a card shared by too many workers) is not done:
    it runs again on resume; other errors are results of the scene; the last row of an index counts."""
    from warp_sdf.planning._runner import read_done, resource_failure

    rows = [{"index": 0, "coverage": 1.0},
            {"index": 1, "error": "OutOfMemoryError: CUDA out of memory. Tried to allocate 324.00 MiB.", "coverage": 0.0},
            {"index": 2, "error": "ValueError: the goal is smaller than the object", "coverage": 0.0},
            {"index": 3, "error": "RuntimeError: CUDA error: out of memory", "coverage": 0.0},
            {"index": 3, "coverage": 0.5}]
    path = tmp_path / "ev.json.scenes.jsonl"
    path.write_text("".join(json.dumps(dict(r, key="k")) + "\n" for r in rows))
    done = read_done(path, "k")
    assert sorted(done) == [0, 2, 3] and done[3]["coverage"] == 0.5
    assert resource_failure(rows[1]) and resource_failure(rows[3]) and not resource_failure(rows[2])
    assert not resource_failure(rows[0])


def _load_script(name):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_shoot_exploit_study_reads_scenes_refuses_shot_rows_and_summarises(tmp_path, capsys):
    """The shooting study (scripts/shoot_exploit_study.py): scene lists, rows of the rollout choice refused (their
    candidates were shot already), and the summary counts the restarts where the planner would take the shot path
    (the model's coverage rose) and Newton's coverage before and after on them."""
    from warp_sdf.planning._runner import settings_key

    study = _load_script("shoot_exploit_study")
    assert study.parse_scenes("0-3,7, 9") == [0, 1, 2, 3, 7, 9]
    st = {"seed": 53, "shape": "l_shape", "model": "flow", "use_collision": True, "use_contact": True,
          "max_pushes": 2, "select": "rollout", "shoot": 30}
    rows = tmp_path / "ev.json.scenes.jsonl"
    rows.write_text(json.dumps({"index": 0, "coverage": 1.0, "key": settings_key(st), "settings": st}) + "\n")
    with pytest.raises(SystemExit):
        study.main(["--rows", str(rows), "--out", str(tmp_path / "s.jsonl")])
    assert "shot already" in capsys.readouterr().err
    out = tmp_path / "s.jsonl"
    out.write_text(json.dumps({"index": 0, "pushes": 1, "restarts": [0, 1], "model_before": [0.8, 1.0],
                               "model_after": [0.95, 1.0], "newton_before": [0.9, 1.0], "newton_after": [0.5, 1.0],
                               "moved_mm": [3.0, 0.0], "seconds": 1.0}) + "\n")
    assert study.main(["--out", str(out), "--analyse"]) == 0
    text = capsys.readouterr().out
    assert "2 restarts shot; the model's coverage rose on 1" in text
    assert "where the planner takes the shot path (1): model 80.0 -> 95.0 % (mean), Newton 90.0 -> 50.0 %" in text
    assert "seeds 100.0 %" in text and "with the shot paths 100.0 %" in text  # the best by the model: restart 1


def test_recheck_newton_reproduces_a_row_made_on_this_kind_of_machine(tmp_path, capsys):
    """scripts/recheck_newton.py re-executes an evaluation row's plan in Newton: a row made on this CPU VM (seed 51's
    first box, F_rigid, commit d4a37d7) reproduces its coverage and final pose; the summary counts agreement, and a
    row whose stored pose is off is reported as apart (so the check can fail)."""
    study = _load_script("recheck_newton")
    src = Path(__file__).resolve().parents[1] / "docs" / "fig3" / "s51k_box.json.scenes.jsonl"
    row = json.loads(src.read_text().splitlines()[0])
    out = study.recheck_row(row)
    assert abs(out["coverage_here"] - row["coverage"]) <= 0.01
    assert out["pose_mm"] <= 2.0 and out["pose_rad"] <= 0.02
    off = dict(out, index=1, coverage_row=0.5, pose_mm=40.0, pose_rad=0.5)
    text = study.summarise([out, off])
    assert "coverage within 1 point: 1 of 2; higher here 1, lower 0" in text
    assert f"within 1 mm and 0.01 rad: {int(out['pose_mm'] <= 1.0 and out['pose_rad'] <= 0.01)}" in text
    # the pieces of the planner the card's bisection runs before re-executing (here on the CPU): real gradients
    assert "|grad|" in study.warm("kernels", {}, "cpu") and "|grad|" in study.warm("backward", {"model": "plan"}, "cpu")
    with pytest.raises(ValueError, match="unknown warm step"):
        study.warm("everything", {}, "cpu")
    worse = dict(out, coverage_here=out["coverage_here"] - 0.5)
    assert "higher on 1, lower on 0 (sign test p = 1)" in study.paired([out], [worse], "abl")
    assert "no scene in common" in study.paired([out], [dict(worse, index=7)], "abl")
    rows = tmp_path / "r.jsonl"
    rows.write_text(json.dumps(row) + "\n")
    res = tmp_path / "re.jsonl"
    assert study.main(["--rows", str(rows), "--out", str(res)]) == 0  # resumable: a second call has nothing to do
    assert study.main(["--rows", str(rows), "--out", str(res)]) == 0
    assert len(res.read_text().splitlines()) == 1
    assert "0 plan(s) to re-execute (1 in" in capsys.readouterr().err


def test_cuda_graph_joins_an_evaluations_settings_and_reaches_its_planner():
    """eval push-plan --cuda-graph [solver|shoot|all]: in the settings only when given (the graphed planner's rows
    are its own; earlier rows keep resuming), and the scene's planner gets the parts asked for."""
    import argparse

    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.evaluate import _settings, scene_config
    from warp_sdf.planning.evaluate import add_arguments as add_eval_arguments

    p = argparse.ArgumentParser()
    add_eval_arguments(p, "push-plan")
    argv = ["--scenes", "1", "--seed", "3", "--json", "x.json"]
    dyn = load_model("rigid_pose")
    st = _settings(p.parse_args(argv))
    assert "cuda_graph" not in st
    cfg = scene_config(st, dyn)
    assert (cfg.cuda_graph, cfg.solver_graph) == (False, False)
    for flags, parts in ((["--cuda-graph"], (True, True)), (["--cuda-graph", "solver"], (False, True))):
        st = _settings(p.parse_args(argv + flags))
        assert st["cuda_graph"] == (flags[1] if len(flags) > 1 else "all")
        cfg = scene_config(st, dyn)
        assert (cfg.cuda_graph, cfg.solver_graph) == parts
