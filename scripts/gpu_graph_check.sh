#!/usr/bin/env bash
# On the device after `gpu_train.sh install`: the CUDA-graph paths of the push planner checked and timed.
#   bash scripts/gpu_graph_check.sh [SCENES]
# 1. the two CUDA tests (graph vs eager: shooting, one-pass Jacobian), if pytest is there;
# 2. scripts/cuda_graph_probe.py --part both (one shooting step, one Jacobian pass: eager vs replay);
# 3. bench plan push on the card, eager (--no-cuda-graph) then graphed, the same scene(s), back to back.
# JSON to $OUT.
set -u
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
n=${1:-1}
if python3 -c "import pytest" 2>/dev/null; then
  python3 -m pytest -q -p no:cacheprovider tests/test_planning_push.py tests/test_planning_problem.py -k cuda_graph 2>&1 | tail -4
else
  echo "no pytest here: tests skipped"
fi
timeout 200 python3 scripts/cuda_graph_probe.py --part both --json "$OUT/probe.json" 2>&1 | grep -v Warning | tail -4
for mode in eager graph; do
  flag=; [ $mode = eager ] && flag=--no-cuda-graph
  timeout 200 python3 -m warp_sdf.cli bench plan --task push --device cuda --scenes "$n" $flag \
    --json "$OUT/bench_plan_push_$mode.json" 2>&1 | grep -v Warning | tail -$((n + 2))
done
