#!/usr/bin/env bash
# One background chain on the device machine: paper-config data, every model, evaluations.
#
# After `bash scripts/gpu_train.sh install` (the four-part Warp wheel, see gpu_train.sh):
#   bash scripts/gpu_chain.sh start PUSH_SCENES HANG_SCENES TRAIN_SECS   # returns at once
#   bash scripts/gpu_train.sh poll SECS                                  # wait, show logs
#   bash scripts/gpu_chain.sh collect                                    # checkpoints + JSON to $OUT
# The chain runs as its own process session (setsid): it outlives the call that started it
# while the machine stays warm. Push and hang data are generated side by side (7 + 8 workers),
# then the five dynamics trainings and the three hang trainings run on the GPU side by side
# for TRAIN_SECS each, then every model is evaluated.
set -eu
R=$PWD
stage=${1:-start}
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
export WARP_SDF_COMMIT=${WARP_SDF_COMMIT:-$(cat /root/w/COMMIT 2>/dev/null || echo unknown)}
L=/root/logs
case "$stage" in
  start)
    push_n=$2; hang_n=$3; secs=$4
    mkdir -p $L /root/data /root/runs
    cat > /root/chain.sh <<CHAIN
set -u
ws() { python3 -m warp_sdf.cli "\$@"; }
( ws datagen push --config paper --seed 0 --scenes $push_n --out /root/data/push-s0 --workers 6 --no-progress > $L/datagen-push.log 2>&1
  ws datagen push --config paper --seed 1 --scenes 300 --out /root/data/push-eval --workers 6 --no-progress > $L/datagen-push-eval.log 2>&1 ) &
ws datagen hang --config paper --seed 0 --scenes $hang_n --out /root/data/hang-s0 --workers 9 --no-progress > $L/datagen-hang.log 2>&1 &
wait
for m in flow direct occupancy pointcloud plan; do
  if [ \$m = plan ]; then kind="flow --grid-shape 70,70 --channels 12,24,32,48"; else kind=\$m; fi
  ws train dynamics --data /root/data/push-s0 --out /root/runs/\$m --model \$kind --device cuda --max-steps ${DYN_STEPS:-4000} \
    --time-limit $secs --no-progress --threads 2 --no-rerun > $L/train-\$m.log 2>&1 &
done
for m in sdf occupancy pointcloud; do
  ws train hang --data /root/data/hang-s0 --out /root/runs/hang-\$m --model \$m --device cuda --max-steps ${HANG_STEPS:-3000} \
    --time-limit $secs --no-progress --threads 2 --no-rerun --val-every 500 --checkpoint-every 500 > $L/train-hang-\$m.log 2>&1 &
done
wait
echo chain-trained > $L/chain.state
CHAIN
    setsid nohup bash /root/chain.sh > $L/chain.log 2>&1 < /dev/null &
    sleep 20; tail -n 2 $L/*.log
    ;;
  collect)
    ws() { python3 -m warp_sdf.cli "$@"; }
    mkdir -p "$OUT/runs"; cks=()
    for m in flow direct occupancy pointcloud plan; do
      ck=/root/runs/$m/model.pt; [ -f "$ck" ] || ck=/root/runs/$m/last.pt
      [ -f "$ck" ] && { cp "$ck" /root/runs/$m.pt; cks+=(--checkpoint /root/runs/$m.pt); }
    done
    ws eval dynamics "${cks[@]}" --data /root/data/push-eval --device cuda --json "$OUT/eval_dynamics.json" --no-progress 2>&1 | tail -12
    hks=()
    for m in sdf occupancy pointcloud; do
      ck=/root/runs/hang-$m/model.pt; [ -f "$ck" ] || ck=/root/runs/hang-$m/last.pt
      [ -f "$ck" ] && { cp "$ck" /root/runs/hang-$m.pt; hks+=(--checkpoint /root/runs/hang-$m.pt); }
    done
    ws eval hang "${hks[@]}" --data /root/data/hang-s0 --split eval --device cuda --json "$OUT/eval_hang.json" 2>&1 | tail -12
    cd /root/runs && tar -cf "$OUT/runs/checkpoints.tar" *.pt */curves.csv */config.json 2>&1 | tail -2
    cp $L/*.log "$OUT/runs/" 2>/dev/null
    python3 -c "import json; print(json.dumps(json.load(open('/root/data/hang-s0/manifest.json')).get('summary'), indent=1))" > "$OUT/hang_summary.json" 2>/dev/null || true
    ls -la "$OUT" "$OUT/runs"
    ;;
esac
