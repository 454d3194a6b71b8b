#!/usr/bin/env bash
# Paper-scale data and training on the device machine (one GPU, 16 cores, no registry).
#
# Before: ../shared/scripts/split-warp-wheel.sh here, and the wheels of trimesh, rtree,
# newton and tqdm (cp312, `pip download --no-deps`) copied into .whl/c; then three device
# calls carrying .whl/a, .whl/b, .whl/c in turn, each copying its part into /root/w.
#
# .whl/c also carries tree.tar (`git archive HEAD`) and COMMIT: the tree is installed from
# that commit, not from the working copy (which may hold a colleague's edit in progress).
#
# Usage there (each stage fits one 10-minute call; state stays in /root between calls):
#   bash scripts/gpu_train.sh install                 # Warp + wheels + this tree into /root/site
#   bash scripts/gpu_train.sh datagen SEED DIR [N]    # push dataset, paper config (N scenes: --scenes)
#   bash scripts/gpu_train.sh train MODEL STEPS SECS  # warp-sdf train dynamics on /root/data/push-s0, CUDA
#   bash scripts/gpu_train.sh eval MODEL              # warp-sdf eval dynamics on /root/data/push-eval
# Results (checkpoint, curves, eval JSON) are copied into $OUT.
set -eu
R=$PWD
stage=${1:-install}
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
export WARP_SDF_COMMIT=${WARP_SDF_COMMIT:-$(cat /root/w/COMMIT 2>/dev/null || echo unknown)}
ws() { python3 -m warp_sdf.cli "$@"; }
case "$stage" in
  install)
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
      --max-steps "$steps" --time-limit "$secs" --no-progress ${TRAIN_FLAGS:-}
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
