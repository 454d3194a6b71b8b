#!/usr/bin/env bash
# On the device after `gpu_train.sh install`: the CUDA-graph paths of the push planner checked and timed.
#   bash scripts/gpu_graph_check.sh [SCENES]
# 1. the CUDA test (shooting: graph vs eager; a fallback fails it), if pytest is there;
# 2. scripts/cuda_graph_probe.py --part both (one shooting step, one Jacobian pass: eager vs replay; the
#    Jacobian is not graphed in the planner, the probe says whether it could be);
# 3. bench plan push on the card, eager (the default), the solver's step graphed (--cuda-graph solver), then both
#    the solver's and the shooting's (--cuda-graph, i.e. all), the same scene(s), back to back;
# 4. the same graphed with the paper-scale F_flow (MODEL, default flow: the model whose graph failed on 2026-12-24
#    with 20 planners on the card, cause open), one process alone on the card; a failed replay check prints the
#    spread of two eager steps beside the replay's error.
# JSON to $OUT. (Step 5 below: the graphed planner on evaluation scenes.)
set -u
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
n=${1:-1}
if python3 -c "import pytest" 2>/dev/null; then
  python3 -m pytest -q -p no:cacheprovider tests/test_planning_push.py tests/test_functionals.py \
    -k "cuda_graph or graphed or caches_take or host_round or solvers_step" 2>&1 | tail -4
else
  echo "no pytest here: tests skipped"
fi
timeout 200 python3 scripts/cuda_graph_probe.py --part both --json "$OUT/probe.json" 2>&1 | grep -v "Converting a tensor\|Consider using\|loss_rel_err" | tail -5
for mode in ${MODES:-eager solver all}; do
  flag=; [ $mode != eager ] && flag="--cuda-graph $mode"
  timeout 200 python3 -P -m warp_sdf.cli bench plan --task push --device cuda --scenes "$n" $flag \
    --json "$OUT/bench_plan_push_$mode.json" > "$OUT/bench_$mode.log" 2>&1
  grep -c "capture failed\|no CUDA graph" "$OUT/bench_$mode.log" | sed "s/^/$mode: captures that fell back: /"
  grep "capture failed\|no CUDA graph" "$OUT/bench_$mode.log" | head -2 | cut -c1-300; tail -$((n + 3)) "$OUT/bench_$mode.log"
done
timeout 300 python3 -P -m warp_sdf.cli bench plan --task push --device cuda --scenes "$n" --cuda-graph --model "${MODEL:-flow}" \
  --json "$OUT/bench_plan_push_graph_${MODEL:-flow}.json" > "$OUT/bench_graph_${MODEL:-flow}.log" 2>&1
echo "rc $? (an illegal memory access kills the process)"
grep -c "capture failed" "$OUT/bench_graph_${MODEL:-flow}.log" | sed "s/^/${MODEL:-flow} graphed: captures that fell back: /"
grep "capture failed" "$OUT/bench_graph_${MODEL:-flow}.log" | head -2 | cut -c1-300; tail -$((n + 2)) "$OUT/bench_graph_${MODEL:-flow}.log"
# 5. the graphed planner against the eager one on evaluation scenes (EVAL scenes of seed 53, default 10 per shape, the
#    default model and rule): coverage in Newton, plan time per scene; rows to $OUT/eval_{eager,all}_SHAPE.json*
for shape in box l_shape; do
  for mode in eager all; do
    flag=; [ $mode != eager ] && flag="--cuda-graph $mode"
    timeout 280 python3 -P -m warp_sdf.cli eval push-plan --scenes "${EVAL:-10}" --seed 53 --shape $shape --device cuda \
      $flag --no-progress --json "$OUT/eval_${mode}_$shape.json" > "$OUT/eval_${mode}_$shape.log" 2>&1
    python3 -c "
import json, sys, numpy as np
rows = [json.loads(l) for l in open('$OUT/eval_${mode}_$shape.json.scenes.jsonl')]
print('$shape $mode', len(rows), 'scenes: median coverage', round(100 * float(np.median([r['coverage'] for r in rows])), 1),
      '%, median plan time', round(float(np.median([r.get('plan_seconds', r.get('seconds', float('nan'))) for r in rows])), 2), 's')
" 2>&1 | tail -1
  done
done
