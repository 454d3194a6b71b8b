"""``warp-sdf demo``: the main job, right after install.

On a built-in scene (an L-shaped object farther from its goal than one push carries it), with the
commands' planner (the shipped F_rigid with its step supervised, the plan chosen by the model's own
execution, 30 shooting steps: ``commands.DEFAULT_SELECT`` / ``DEFAULT_SHOOT``; ``--model plan
--select violation`` is the paper's): plan on the CPU (the phase search, 20 restarts, the learned
H_F), execute the plan open loop in Newton, print the coverage, and write into ``--out``:

* ``demo.rrd``: rerun recording (scene, the optimiser's iterations, planned and simulated motion);
* ``demo.png``: the result (goal, start, planned and simulated final footprints, pusher path);
* ``demo.json``: the plan (a plan file for ``warp-sdf check push``), its check and the scene;
* ``scene.json``: the scene, to re-plan with ``warp-sdf plan push --scene``.

``--quick`` is the short form the test suite runs: one push phase at most and a few
solver iterations (the same code path; its plan need not reach the goal).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

__all__ = ["DEMO_SCENE", "demo_scene", "add_arguments", "run"]

#: The built-in scene (JSON of :func:`warp_sdf.planning.scenes.push_scene_from_dict`): an
#: L-shaped block 31.5 cm from the centre of its goal square (half side 9 cm; the block of scene 3 of the
#: evaluation stream seed 50, L-shapes, turned 2.9 degrees): farther than one push phase carries it (10 steps
#: of at most 2.4 cm), so the commands' planner finds no one-push plan and solves it with two pushes and a
#: free phase between them (2026-12-24, 2 CPU cores: one push infeasible, two pushes feasible at 0.89x their
#: tolerances, 100 % coverage in Newton, 164 s of planning, 173 s in all).
DEMO_SCENE = {
    "format": "warp-sdf-push-scene",
    "format_version": 1,
    "shape": {"kind": "l_shape", "params": {"size_x": 0.07497039491981693, "size_y": 0.10412411281891101,
                                            "arm_x": 0.03350006008584827, "arm_y": 0.0604713682590772},
              "height": 0.05446510061127169},
    "pusher_radius": 0.020632204174002314,
    "object_pose0": [-0.115, 0.0, 0.05],
    "pusher_xy0": [-0.21, 0.02],
    "goal": {"center": [0.2, 0.0], "half_extent": 0.09},
    "table_half_extent": 0.3,
}


def demo_scene():
    from warp_sdf.planning.scenes import push_scene_from_dict

    return push_scene_from_dict(DEMO_SCENE, where="the demo scene")


def add_arguments(parser: argparse.ArgumentParser, subcommand: str | None = None) -> None:
    parser.add_argument("--out", default="warp-sdf-demo", metavar="DIR", help="where the outputs go")
    parser.add_argument("--model", default=None,
                        help="dynamics model (default: rigid_pose, the shipped F_rigid with its step supervised; the "
                             "paper's F_flow: plan)")
    parser.add_argument("--quick", action="store_true", help="the short form (one push phase, few iterations)")
    from warp_sdf.planning.commands import add_plan_choice_arguments

    add_plan_choice_arguments(parser)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def run(args) -> int:
    import torch

    from warp_sdf.planning.commands import ProgressPrinter, load_model, plan_choice, print_outcome
    from warp_sdf.planning.pipeline import config_for, plan_and_check, plot_outcome, record_outcome
    from warp_sdf.sim.storage import json_safe

    if args.threads:
        torch.set_num_threads(int(args.threads))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = demo_scene()
    select, shoot = plan_choice(args)
    dyn = load_model(args.model, "cpu")
    cfg = config_for(dyn, select=select, shoot_iterations=shoot)
    if args.quick:
        cfg = dataclasses.replace(cfg, max_push_phases=1, solver=dataclasses.replace(
            cfg.solver, outer_iterations=2, inner_iterations=4), place_solver=dataclasses.replace(
            cfg.place_solver, outer_iterations=2, inner_iterations=5), prefix_solver=None,
            shoot_iterations=min(shoot, 3))
    print(f"warp-sdf demo: an L-shaped block to push into the goal region; model: {dyn.describe()}"
          f"{' (quick form)' if args.quick else ''}", file=sys.stderr)
    (out / "scene.json").write_text(json.dumps(scene.to_dict(), indent=1))
    outcome = plan_and_check(scene, dyn, cfg, progress=ProgressPrinter(), model=dyn.describe())
    print_outcome(outcome)
    (out / "demo.json").write_text(json.dumps(json_safe(outcome.to_json()), indent=1, allow_nan=False))
    from warp_sdf import viz

    rec = viz.new_recording(out / "demo.rrd", application_id="warp_sdf_demo")
    record_outcome(rec, outcome)
    del rec
    plot_outcome(outcome, out / "demo.png")
    print(f"wrote {out}/demo.rrd (rerun {out}/demo.rrd), demo.png, demo.json, scene.json "
          f"in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0
