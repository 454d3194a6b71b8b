"""Where a push plan's miss comes from: the planner or the model.

For every row of an `eval push-plan` run, the plan's pusher path is executed open loop by the model
(`planning.push.rollout_push`) and compared with the plan's own final object pose and with Newton's
(stored in the row): plan-model is the drift the planner took within H_F's tolerance, model-newton the
model's error over the whole path (docs/results.md, Fig. 3).

    python tools/rollout_vs_newton.py EVAL.json.scenes.jsonl [MODEL]
"""
import json, sys, numpy as np, torch
torch.set_num_threads(1)
from warp_sdf.planning.evaluate import eval_scene
from warp_sdf.planning.commands import load_model
from warp_sdf.planning.pipeline import config_for
from warp_sdf.planning.push import build_push_problem, rollout_push

rows_file, model_name = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else None)
dyn = load_model(model_name)
cfg = config_for(dyn)
for line in open(rows_file):
    r = json.loads(line)
    scene = eval_scene(r["settings"], r["index"])
    spec = build_push_problem(scene, dyn, r["push_phases"], cfg)
    path = np.concatenate([np.asarray(scene.pusher_xy0)[None], np.asarray(r["pusher_xy"])], 0)
    poses = torch.zeros(1, len(path), 3, dtype=torch.float64)
    poses[0, :, :2] = torch.as_tensor(path)
    qo, rms = rollout_push(spec.problem, dyn, poses)
    m = qo[0, -1].double().numpy()
    p = np.array(r["predicted_final_pose"]); s = np.array(r["simulated_final_pose"])
    d = lambda a, b: (1000 * np.linalg.norm(a[:2] - b[:2]), a[2] - b[2])
    print(f"{r['kind'][:3]} {r['index']}: cov newton {r['coverage']:.2f} model {scene.coverage(m):.2f} | "
          "plan-model %.0f mm %+.2f rad | model-newton %.0f mm %+.2f rad | start-newton %.0f mm %+.2f rad" % (
              *d(p, m), *d(m, s), *d(np.asarray(scene.object_pose0), s)), flush=True)
