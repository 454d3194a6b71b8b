#!/usr/bin/env bash
# Paper-scale data and training on the device machine (one GPU, 16 cores, no registry).
#
# Before: ../shared/scripts/split-warp-wheel.sh here, and the wheels of trimesh, rtree,
# newton and tqdm (cp312, `pip download --no-deps`). The tree itself travels with every call
# (24 MB at 328e772) and one call carries at most 64 MiB with it, so the Warp wheel is re-split into four parts of
# 36 MiB (.whl/a-d: join the parts, `split -b 37748736`, part-aa..ad), the other wheels into .whl/d; then four
# device calls carrying .whl/a, .whl/b, .whl/c, .whl/d in turn, each copying its part into /root/w.
#
# .whl/e carries tree.tar (`git archive HEAD`) and COMMIT (with the newton wheel; then `install`): the tree is installed from
# that commit, not from the working copy (which may hold a colleague's edit in progress). The commands run with
# `python3 -P` (no working directory on sys.path), so the installed tree is what runs, and its rows' `source` says
# COMMIT (WARP_SDF_COMMIT): the device's copy of the working tree carries a .git of an older HEAD (2026-12-24: rows
# made by a70f873's files said 8940342, dirty), which `python3 -m` from the repository root would have reported.
#
# Usage there (each stage fits one 10-minute call; state stays in /root between calls):
#   bash scripts/gpu_train.sh install                 # Warp + wheels + this tree into /root/site
#   bash scripts/gpu_train.sh datagen SEED DIR [N]    # push dataset, paper config (N scenes: --scenes)
#   bash scripts/gpu_train.sh train MODEL STEPS SECS  # warp-sdf train dynamics on /root/data/push-s0, CUDA
#   bash scripts/gpu_train.sh eval MODEL              # warp-sdf eval dynamics on /root/data/push-eval
# Long stages run as their own process sessions (setsid), so they outlive the call that
# started them while the machine stays warm -- and only then: the machine goes back about 30 s after the last call
# ends, and a fresh one has nothing of the run (2026-12-25: a Fig. 3 run lost that way while the rows were being
# looked at here). Keep a `poll SECS` / `fig3poll SECS` call running until the run is done; `poll SECS` waits for
# them and shows their logs:
#   bash scripts/gpu_train.sh start                   # install, eval set (seed 1, 300 scenes), smoke-train
#                                                     # every model on it, bench, then paper datagen in the background
#   bash scripts/gpu_train.sh launch STEPS SECS MODEL...  # background training of each MODEL on push-s0
#                                                     # (flow, direct, occupancy, pointcloud; plan = 70x70 F_flow)
#   bash scripts/gpu_train.sh poll SECS               # wait until no background job is left (or SECS)
#   bash scripts/gpu_train.sh collect MODEL...        # one eval of all models; checkpoints + JSON to $OUT
#   bash scripts/gpu_train.sh timings                 # bench plan (hang: cuda and cpu; push: cuda), bench train hang
#                                                     # and dynamics (cuda and cpu); PARTS="hang push train dyn"
#   bash scripts/gpu_train.sh quick N SECS MODEL...   # one call: push data (N scenes) + eval set, MODELs trained
#                                                     # side by side for SECS (70 x 70 grid), one evaluation
#   bash scripts/gpu_train.sh fig3 NAME N SECS [FLAGS...]  # eval push-plan on cuda, box and L-shape scenes 0..N-1
#                                                     # (seed 50, WORKERS processes), FLAGS passed on (e.g. --model
#                                                     # direct); stops after SECS, resumes from /root/fig3 next call
#   bash scripts/gpu_train.sh fig3pair N SECS         # the two Fig. 3 configs side by side on the same scenes: F_flow
#                                                     # with the paper's rule ("flow") and F_rigid + rollout choice +
#                                                     # 30 shooting steps ("rigidS", the default), boxes and L-shapes
#                                                     # (four evaluations of WORKERS/4 processes each), resumable
#   bash scripts/gpu_train.sh fig3flow N SECS         # the paper's planner (F_flow, least violation) on box and L-shape
#                                                     # scenes 0..N-1 side by side (WORKERS/2 processes each), resuming
#                                                     # from the rows in docs/fig3 (flow_box, flow_l): only the missing
#                                                     # scenes are planned; rows to $OUT/fig3
#   bash scripts/gpu_train.sh fig3paper N SECS MODEL...  # Fig. 3 with paper-config models (flow, direct: 140 x 140) and the
#                                                     # paper's rule (--select violation): box and L-shape scenes 0..N-1 of
#                                                     # seed 50, every (model, shape) side by side with WORKERS (default 2)
#                                                     # processes, resuming from the rows in docs/fig3/h100
#                                                     # (MODEL140TAG_SHAPE); rows to $OUT/fig3; FLAGS (e.g. "--no-collision
#                                                     # --no-contact") go to eval push-plan, TAG (e.g. -ablation) into names
#   bash scripts/gpu_train.sh paper12 SECS [MODEL...] # issue 12's rows: the paper push set (seed 0) and the eval set (seed 1,
#                                                     # 300 scenes) made here if missing, a 15-step throughput probe, then each
#                                                     # MODEL (default flow) in the paper configuration (140 x 140) trained in
#                                                     # the background side by side for SECS, all with the same max-steps, set
#                                                     # so the cosine schedule ends at SECS when the card is shared n ways;
#                                                     # runs /root/runs/paper12 (flow) and paper12-MODEL; then `poll SECS` and
#                                                     # `collect paper12 paper12-direct ...`
#   bash scripts/gpu_train.sh fig3bg N SECS MODEL...  # fig3paper in the background (same environment: WORKERS, FLAGS, TAG)
#   bash scripts/gpu_train.sh fig3both N SECS MODEL...  # fig3bg of the Fig. 3 run (WORKERS, default 3) and of its ablation
#                                                     # (ABL_WORKERS, default 1; TAG=-ablation) side by side, one budget
#   RUNS="TAG=FLAGS;..." bash scripts/gpu_train.sh fig3tags N SECS MODEL...  # fig3bg per entry of RUNS, side by side
#   bash scripts/gpu_train.sh newtoncheck ROWS I,J [K]  # re-execute ROWS' plans I, J in Newton here: with CUDA hidden,
#                                                     # visible, after one piece of the planner on cuda (kernels, model,
#                                                     # model backward), and after planning scene K on cuda, each in its
#                                                     # own process (compare with docs/fig3/h100/recheck/); alone on the
#                                                     # card (beside 20 planners its CUDA steps ran out of memory)
#   bash scripts/gpu_train.sh fig3poll SECS           # wait up to SECS for it, then bring back its rows so far ($OUT/fig3.tgz)
#                                                     # (note: a call's own command line holds what it names: kill
#                                                     # with a pattern like "[w]arp_sdf", which does not match itself)
# Results (checkpoint, curves, eval JSON) are copied into $OUT.
set -eu
R=$PWD
stage=${1:-install}
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
export WARP_SDF_COMMIT=${WARP_SDF_COMMIT:-$(cat /root/w/COMMIT 2>/dev/null || echo unknown)}
ws() { python3 -P -m warp_sdf.cli "$@"; }
# the file-name suffix of SEED's scene stream (none for 50, the Fig. 3 stream): fig3paper's rows, fig3bg's logs
seed_suffix() { [ "${SEED:-50}" = 50 ] || echo "-s$SEED"; }
# the device has no rerun-sdk: training writes its curves to CSV only there (no .rrd)
RR=$(python3 -c "import rerun" 2>/dev/null || echo --no-rerun)
case "$stage" in
  start)
    bash "$R/scripts/gpu_train.sh" install
    ws datagen push --config paper --seed 1 --scenes 300 --out /root/data/push-eval --workers 15 --no-progress
    mkdir -p /root/logs
    setsid nohup python3 -P -m warp_sdf.cli datagen push --config paper --seed 0 --out /root/data/push-s0 \
      --workers 14 --no-progress > /root/logs/datagen.log 2>&1 < /dev/null &
    for m in flow direct occupancy pointcloud; do
      ws train dynamics --data /root/data/push-eval --out /root/runs/smoke-$m --model $m --device cuda \
        --max-steps 4 --batch-size 8 --val-every 2 --val-max-samples 16 --no-progress --no-rerun 2>&1 | tail -2
    done
    ws bench train --data /root/data/push-eval --json "$OUT/bench_train_cuda.json" --model flow --device cuda \
      --batch-size 64 --steps 20 --warmup 5 2>&1 | tail -12
    ;;
  launch)
    steps=$2; secs=$3; shift 3
    mkdir -p /root/logs
    for m in "$@"; do
      # "plan": the planning-time F_flow (70 x 70 model grid, narrow U-Net)
      if [ "$m" = plan ]; then kind="flow --grid-shape 70,70 --channels 12,24,32,48"; else kind=$m; fi
      setsid nohup python3 -P -m warp_sdf.cli train dynamics --data /root/data/push-s0 --out /root/runs/$m --model $kind \
        --device cuda --max-steps "$steps" --time-limit "$secs" --no-progress --threads 2 $RR ${TRAIN_FLAGS:-} \
        > /root/logs/train-$m.log 2>&1 < /dev/null &
    done
    sleep 60; tail -n 3 /root/logs/train-*.log; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
    ;;
  poll)
    secs=$2; t0=$(date +%s)
    while pgrep -f "warp_sdf.cli (datagen|train)" > /dev/null && [ $(( $(date +%s) - t0 )) -lt "$secs" ]; do sleep 10; done
    for f in /root/logs/*.log; do echo "== $f"; tail -n 4 "$f"; done
    pgrep -fa "warp_sdf.cli (datagen|train)" | cut -c1-150 || echo "no background job left"
    nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
    ;;
  collect)
    shift; cks=(); mkdir -p "$OUT/runs"
    for m in "$@"; do
      ck=/root/runs/$m/model.pt; [ -f "$ck" ] || ck=/root/runs/$m/best.pt
      cp "$ck" "/root/runs/$m.pt"; cks+=(--checkpoint "/root/runs/$m.pt")
    done
    ws eval dynamics "${cks[@]}" --data /root/data/push-eval --device cuda --json "$OUT/eval_paper.json" --no-progress 2>&1 | tail -20
    tar -cf "$OUT/runs/checkpoints.tar" -C /root/runs $(for m in "$@"; do echo $m.pt $m/curves.csv $m/config.json; done) 2>&1 | tail -2
    cp /root/logs/*.log "$OUT/runs/" 2>/dev/null; ls -la "$OUT" "$OUT/runs"
    ;;

  quick)
    # everything of the push models in one call (after install): a paper-config training set of
    # N scenes (seed 0) and the 300-scene evaluation set (seed 1), each MODEL trained side by side
    # for SECS on the planning model's 70 x 70 grid and widths, one evaluation of all, checkpoints
    # and JSON to $OUT.  Usage: quick N SECS MODEL...   (flow, direct, occupancy, pointcloud)
    n=$2; secs=$3; shift 3
    mkdir -p /root/logs /root/runs "$OUT/runs"
    ws datagen push --config paper --seed 1 --scenes 300 --out /root/data/push-eval --workers 15 --no-progress \
      > /root/logs/datagen-eval.log 2>&1
    ws datagen push --config paper --seed 0 --scenes "$n" --out /root/data/push-s0 --workers 15 --no-progress \
      > /root/logs/datagen.log 2>&1
    tail -n 2 /root/logs/datagen.log
    for m in "$@"; do
      setsid nohup python3 -P -m warp_sdf.cli train dynamics --data /root/data/push-s0 --out /root/runs/$m --model $m \
        --grid-shape 70,70 --channels 12,24,32,48 --device cuda --max-steps 1000000 --time-limit "$secs" \
        --no-progress --threads 2 $RR > /root/logs/train-$m.log 2>&1 < /dev/null &
    done
    sleep 45; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
    wait
    cks=()
    for m in "$@"; do tail -n 2 /root/logs/train-$m.log; ck=/root/runs/$m/model.pt; [ -f "$ck" ] || ck=/root/runs/$m/last.pt
      cp "$ck" "/root/runs/$m.pt"; cks+=(--checkpoint "/root/runs/$m.pt"); done
    cp /root/logs/*.log /root/runs/
    tar -cf "$OUT/runs/checkpoints.tar" -C /root/runs $(for m in "$@"; do echo $m.pt $m/curves.csv $m/config.json; done) \
      $(cd /root/runs && ls *.log)
    ws eval dynamics "${cks[@]}" --data /root/data/push-eval --device cuda --json "$OUT/eval_quick.json" \
      --no-progress 2>&1 | tail -12
    ;;
  fig3)
    name=$2; n=$3; secs=$4; shift 4
    mkdir -p /root/fig3 "$OUT/fig3"; t0=$(date +%s)
    for shape in box l_shape; do
      left=$(( secs - ($(date +%s) - t0) )); [ "$left" -gt 20 ] || break
      timeout "$left" python3 -P -m warp_sdf.cli eval push-plan --scenes "$n" --seed 50 --shape $shape --device cuda \
        --workers "${WORKERS:-12}" --json /root/fig3/${name}_$shape.json --no-progress "$@" 2>&1 | tail -4 || true
    done
    cp /root/fig3/${name}_* "$OUT/fig3/" 2>/dev/null; wc -l /root/fig3/*.jsonl
    ;;
  fig3pair)
    n=$2; secs=$3; mkdir -p /root/fig3 "$OUT/fig3"; w=$(( ${WORKERS:-16} / 4 )); [ "$w" -ge 1 ] || w=1
    for shape in box l_shape; do
      timeout "$secs" python3 -P -m warp_sdf.cli eval push-plan --scenes "$n" --seed 50 --shape $shape --device cuda \
        --workers $w --json /root/fig3/flow_$shape.json --no-progress --model plan --select violation \
        > /root/fig3/flow_$shape.log 2>&1 &
      timeout "$secs" python3 -P -m warp_sdf.cli eval push-plan --scenes "$n" --seed 50 --shape $shape --device cuda \
        --workers $w --json /root/fig3/rigidS_$shape.json --no-progress --model rigid --select rollout --shoot 30 \
        > /root/fig3/rigidS_$shape.log 2>&1 &
    done
    sleep 90; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader; wait
    tail -n 3 /root/fig3/*.log; cp /root/fig3/* "$OUT/fig3/" 2>/dev/null; wc -l /root/fig3/*.jsonl
    ;;
  fig3flow)
    n=$2; secs=$3; mkdir -p /root/fig3 "$OUT/fig3"; w=$(( ${WORKERS:-16} / 2 )); [ "$w" -ge 1 ] || w=1
    for shape in box l; do
      kind=$shape; [ "$shape" = l ] && kind=l_shape
      [ -f /root/fig3/flow_$shape.json.scenes.jsonl ] || cp "$R/docs/fig3/flow_$shape.json.scenes.jsonl" /root/fig3/
      timeout "$secs" python3 -P -m warp_sdf.cli eval push-plan --scenes "$n" --seed 50 --shape $kind --device cuda \
        --workers $w --json /root/fig3/flow_$shape.json --no-progress --model plan --select violation \
        > /root/fig3/flow_$shape.log 2>&1 &
    done
    sleep 90; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader; wait
    tail -n 3 /root/fig3/flow_*.log; cp /root/fig3/flow_* "$OUT/fig3/" 2>/dev/null; wc -l /root/fig3/*.jsonl
    ;;
  fig3paper)
    n=$2; secs=$3; shift 3; w=${WORKERS:-2}; mkdir -p /root/fig3 "$OUT/fig3"
    # one planner holds up to ~30 GB of the network's graph at 140 x 140 if let: every process gets an equal share
    # of the card for its graph (WARP_SDF_GRAPH_MEMORY_GB, default 70 % of the card over the processes; the Jacobian then goes
    # in pieces of rows that fit, and a pass that still runs out splits in halves); expandable segments keep the
    # freed memory usable. FLAGS are passed on to eval push-plan, TAG goes into the names (e.g. TAG=-ablation
    # FLAGS="--no-collision --no-contact"); SEED (default 50, the Fig. 3 stream) another stream, named -sSEED
    export PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True
    procs=${PLANNERS:-$(( $# * 2 * w ))}  # PLANNERS: all the planners on the card, where two runs share it
    card=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)  # MiB
    export WARP_SDF_GRAPH_MEMORY_GB=${WARP_SDF_GRAPH_MEMORY_GB:-$(python3 -c "print(round(0.7 * $card / 1024 / $procs, 2))")}
    echo "$procs planners, graph budget $WARP_SDF_GRAPH_MEMORY_GB GB each"
    seed=${SEED:-50}; sx=$(seed_suffix)  # SEED: another scene stream (its own files)
    for model in "$@"; do
      for shape in box l_shape; do
        name=${model}140${TAG:-}${sx}_$shape; f=/root/fig3/$name.json.scenes.jsonl
        [ -f "$f" ] || [ ! -f "$R/docs/fig3/h100/$name.json.scenes.jsonl" ] || cp "$R/docs/fig3/h100/$name.json.scenes.jsonl" "$f"
        timeout "$secs" python3 -P -m warp_sdf.cli eval push-plan --scenes "$n" --seed "$seed" --shape $shape --device cuda \
          --workers $w --json "/root/fig3/$name.json" --no-progress --model $model --select violation ${FLAGS:-} \
          > "/root/fig3/$name.log" 2>&1 &
      done
    done
    ( for i in $(seq 1 $(( secs / 60 ))); do sleep 60
        nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader; done ) > "/root/fig3/smi${TAG:-}$sx.log" 2>&1 &
    smi=$!
    sleep 90; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
    for j in $(jobs -p); do [ "$j" = "$smi" ] || wait "$j" || true; done; kill $smi 2>/dev/null || true
    cat "/root/fig3/smi${TAG:-}$sx.log"; tail -n 3 /root/fig3/*140*_*.log; cp /root/fig3/*140*_* "$OUT/fig3/" 2>/dev/null
    wc -l /root/fig3/*140*_*.jsonl; grep -c OutOfMemory /root/fig3/*140*_*.jsonl || true
    ;;
  fig3bg)
    # fig3paper in the background (its own process session): a call that is cut off loses nothing; `fig3poll SECS`
    # waits and brings back the rows so far
    # (export WORKERS, FLAGS, TAG for them to reach it; the script runs from a copy, so that the next call's
    # re-sent tree cannot change it under the running bash)
    # (one copy and log per TAG and SEED: runs of two TAGs or seeds side by side, see fig3both)
    lx=${TAG:-}$(seed_suffix)
    mkdir -p /root/fig3; shift; cp "$R/scripts/gpu_train.sh" "/root/fig3/gpu_train$lx.sh"
    # (a plain command in the background, not `cd ... && setsid ... &`: that backgrounds a subshell which keeps
    # this call's stdout open until the run ends, so `fig3both ... | tail` waited for the whole run, 2026-12-24)
    cd "$R" || exit 1
    OUT=/root/fig3/out setsid nohup bash "/root/fig3/gpu_train$lx.sh" fig3paper "$@" \
      > "/root/fig3/run$lx.out" 2>&1 < /dev/null &
    sleep 30; cat "/root/fig3/run$lx.out"
    ;;
  fig3both)
    # the Fig. 3 run and its ablation (TAG=-ablation, no H_coll / H_PoC) side by side in the background: WORKERS
    # (default 3) and ABL_WORKERS (default 1) processes per (model, shape), the graph budget shared by all of them
    n=$2; secs=$3; shift 3; w=${WORKERS:-3}; a=${ABL_WORKERS:-1}
    export PLANNERS=$(( $# * 2 * (w + a) ))
    WORKERS=$w TAG= FLAGS= bash "$R/scripts/gpu_train.sh" fig3bg "$n" "$secs" "$@"
    WORKERS=$a TAG=-ablation FLAGS="--no-collision --no-contact" bash "$R/scripts/gpu_train.sh" fig3bg "$n" "$secs" "$@"
    ;;
  fig3tags)
    # several fig3bg runs side by side, one per "TAG=FLAGS" entry of RUNS (';'-separated), WORKERS (default 2)
    # processes per (run, model, shape), the graph budget shared by all of them; e.g.
    #   RUNS="-rollout=--select rollout --shoot 30;-outer16=--outer-iterations 16" bash ... fig3tags 50 1300 flow direct
    n=$2; secs=$3; shift 3; w=${WORKERS:-2}
    IFS=';' read -ra runs <<< "${RUNS:?RUNS=\"TAG=FLAGS;...\" is needed}"
    export PLANNERS=$(( $# * 2 * w * ${#runs[@]} ))
    for r in "${runs[@]}"; do
      case "$r" in *=*) ;; *) echo "RUNS entry without TAG=FLAGS: '$r'"; exit 2 ;; esac
      tag=$(echo "${r%%=*}" | tr -d '[:space:]'); flags=${r#*=}
      echo "run '$tag': $flags"
      WORKERS=$w TAG="$tag" FLAGS="$flags" bash "$R/scripts/gpu_train.sh" fig3bg "$n" "$secs" "$@"
    done
    ;;
  fig3poll)
    secs=$2; t=0
    while [ $t -lt "$secs" ] && pgrep -f "[w]arp_sdf.cli eval push-plan" > /dev/null; do sleep 10; t=$((t + 10)); done
    # one archive: at most 8 files come back from a call
    (cd /root/fig3 && tar czf "$OUT/fig3.tgz" $(ls *140*_* smi*.log run*.out 2>/dev/null)) || true
    tail -n 2 /root/fig3/smi*.log 2>/dev/null || true; wc -l /root/fig3/*140*_*.jsonl 2>/dev/null || echo "no rows yet"
    pgrep -f "[w]arp_sdf.cli eval push-plan" > /dev/null && echo "still running" || { echo "done"; cat /root/fig3/run*.out; }
    ;;
  newtoncheck)
    # does the card's Newton check reproduce this VM's? (docs/results.md, Fig. 3: rows planned on the cards did not)
    rows=$2; idx=$3; first=${4:-}; mkdir -p "$OUT/newtoncheck"
    recheck() {  # OUT-NAME ARGS...: the rows' plans I,J re-executed in a fresh process, after ARGS' warm-up
      local name=$1; shift
      python3 -P "$R/scripts/recheck_newton.py" --rows "$R/$rows" --indices "$idx" --out "$OUT/newtoncheck/$name.jsonl" \
        "$@" 2>&1 | grep -v "^Module\|took"
    }
    CUDA_VISIBLE_DEVICES= recheck no_cuda
    recheck cuda_visible
    for w in kernels model backward; do recheck after_$w --warm $w --device cuda; done  # one piece of the planner
    [ -z "$first" ] || recheck after_cuda_plan --plan-first "$first" --device cuda
    ;;
  paper12)
    secs=$2; shift 2; models=("${@:-flow}"); [ ${#models[@]} -gt 0 ] || models=(flow)
    bs=${BS:-64}; mkdir -p /root/logs /root/runs
    [ -f /root/data/push-s0/manifest.json ] || ws datagen push --config paper --seed 0 --out /root/data/push-s0 \
      --workers 15 --no-progress > /root/logs/datagen.log 2>&1
    [ -f /root/data/push-eval/manifest.json ] || ws datagen push --config paper --seed 1 --scenes 300 \
      --out /root/data/push-eval --workers 15 --no-progress > /root/logs/datagen-eval.log 2>&1
    tail -n 2 /root/logs/datagen*.log
    ws bench train --data /root/data/push-s0 --model flow --device cuda --batch-size $bs --steps 15 --warmup 5 \
      --json /root/logs/bench12.json 2>&1 | tail -4
    sps=$(python3 -c "import json; print(json.load(open('/root/logs/bench12.json'))['results'][0]['pipelined_samples_per_s'])")
    # the card shared n ways; 0.8: validation and checkpoints (the single run of 2026-12-22 kept 0.62 of the probe
    # with validation every 1000 steps)
    steps=${STEPS:-$(python3 -c "print(max(200, int(0.8 * $secs * $sps / $bs / ${#models[@]})))")}
    echo "probe samples/s $sps, ${#models[@]} model(s) -> max-steps $steps each"
    for m in "${models[@]}"; do
      name=paper12; [ "$m" = flow ] || name=paper12-$m
      setsid nohup python3 -P -m warp_sdf.cli train dynamics --data /root/data/push-s0 --out /root/runs/$name --model $m \
        --device cuda --batch-size $bs --max-steps "$steps" --time-limit "$secs" --val-every ${VAL_EVERY:-2000} \
        --val-max-samples 512 --no-progress --threads 4 $RR ${TRAIN_FLAGS:-} > /root/logs/train-$name.log 2>&1 < /dev/null &
    done
    sleep 45; tail -n 3 /root/logs/train-paper12*.log; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
    ;;
  timings)
    # planning and training timings on the card, CPU rows of the same machine beside them (16 threads);
    # PARTS (default "hang push train") picks what runs, in that order
    mkdir -p /root/logs
    parts=${PARTS:-hang push train dyn}
    case " $parts " in *" train "*)
      ws datagen hang --config paper --seed 5 --scenes train=8,test=4 --out /root/data/hang-tiny --workers 1 --no-progress \
        > /root/logs/datagen-tiny.log 2>&1 & ;; esac
    case " $parts " in *" dyn "*)
      [ -f /root/data/push-bench/manifest.json ] || ws datagen push --config paper --seed 7 --scenes 24 \
        --out /root/data/push-bench --workers 4 --no-progress > /root/logs/datagen-push-bench.log 2>&1 & ;; esac
    case " $parts " in *" hang "*)
      ws bench plan --task hang --device ${HANG_DEVICES:-cuda,cpu} --scenes ${HANG_SCENES:-3} --threads 16 \
        --json "$OUT/bench_plan_hang.json" 2>&1 | tail -12 ;; esac
    case " $parts " in *" push "*)
      ws bench plan --task push --device cuda --scenes 2 --json "$OUT/bench_plan_push_cuda.json" 2>&1 | tail -8 ;; esac
    case " $parts " in *" train "*)
      wait
      ws bench train --job hang --data /root/data/hang-tiny --model sdf --device ${TRAIN_DEVICES:-cuda,cpu} --threads 16 --batch-size 32 \
        --steps 10 --warmup 3 --json "$OUT/bench_train_hang.json" 2>&1 | tail -8 ;; esac
    case " $parts " in *" dyn "*)
      wait
      # the planning F_flow (70 x 70) and the 140 x 140 paper-config F_flow, card and CPU
      ws bench train --data /root/data/push-bench --model flow --set grid_shape=70,70 --channels 12,24,32,48 \
        --device ${TRAIN_DEVICES:-cuda,cpu} --threads 16 --batch-size 64 --steps 20 --warmup 5 --json "$OUT/bench_train_dyn_plan.json" 2>&1 | tail -8
      ws bench train --data /root/data/push-bench --model flow --device ${TRAIN_DEVICES:-cuda,cpu} --threads 16 --batch-size 64 \
        --steps 20 --warmup 5 --json "$OUT/bench_train_dyn_paper.json" 2>&1 | tail -8 ;; esac
    ;;
  install)
    # no tree.tar carried (the tree that travels with every call is HEAD's when the checkout is clean): the working
    # copy's files, without docs/ and the wheels
    [ -f /root/w/tree.tar ] || tar -cf /root/w/tree.tar --exclude=./docs --exclude=./.whl --exclude=./.git .
    cd /root/w && { [ -f "$(cat NAME)" ] || cat part-* > "$(cat NAME)"; }
    echo "$(cat SHA256)  $(cat NAME)" | sha256sum -c -
    python3 -m pip install -q --no-index --no-deps --target /root/site /root/w/*.whl 2>&1 | tail -2
    mkdir -p /root/data /root/runs
    rm -rf /root/tree && mkdir -p /root/tree && tar -xf /root/w/tree.tar -C /root/tree
    cd /root/tree && python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /root/site --upgrade . 2>&1 | tail -1
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
    python3 -c "import torch, warp, newton, trimesh, warp_sdf; print('torch', torch.__version__, torch.cuda.is_available(), 'warp', warp.__version__)"
    ;;
  datagen)
    seed=$2; dir=$3; n=${4:-}
    extra=(); [ -n "$n" ] && extra=(--scenes "$n")
    ws datagen push --config paper --seed "$seed" --out "$dir" --workers 15 --no-progress "${extra[@]}"
    python3 -c "import json,sys; m=json.load(open('$dir/manifest.json')); print(json.dumps(m.get('summary'), indent=1))" | tee "$OUT/datagen_$seed.json"
    ;;
  train)
    model=$2; steps=$3; secs=$4
    ws train dynamics --data /root/data/push-s0 --out /root/runs/$model --model "$model" --device cuda \
      --max-steps "$steps" --time-limit "$secs" --no-progress $RR ${TRAIN_FLAGS:-}
    cp /root/runs/$model/*.csv "$OUT/" 2>/dev/null || true
    ls -la /root/runs/$model
    ;;
  eval)
    model=$2
    ck=/root/runs/$model/best.pt; [ -f "$ck" ] || ck=/root/runs/$model/last.pt
    ws eval dynamics --checkpoint "$ck" --data /root/data/push-eval --device cuda --json "$OUT/eval_$model.json"
    cp "$ck" "$OUT/${model}.pt"
    ;;
esac
