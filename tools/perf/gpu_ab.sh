#!/usr/bin/env bash
# A/B of the CUDA targets on one device machine, in one call: an older tree against the working tree.
# Here:   rm -rf old_tree && mkdir old_tree && git archive <sha> | tar -x -C old_tree
#         (old_tree/ is git-ignored: name it in the run's carry, with .whl/c for the last wheel part)
# There:  bash scripts/gpu_run.sh tests   (installs Warp and the working tree into /root/site), then
#         bash tools/perf/gpu_ab.sh            (writes $OUT/ab_<tree>.json, $OUT/ab_new.json and their tables)
set -u
R=$PWD
# every *_tree/ present (old_tree, head_tree, ...) against the working tree ("new"), in one run
trees=""
for t in "$R"/*_tree; do
  [ -d "$t" ] || continue
  name=$(basename "$t" _tree)
  python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /root/site_$name "$t" 2>&1 | tail -1
  trees="$trees $name"
done
cd /tmp
for which in $trees new; do
  if [ $which = new ]; then PP=/root/site; else PP=/root/site_$which:/root/site; fi
  PYTHONPATH=$PP WARP_CACHE_PATH=/root/wcache_$which WARP_SDF_COMMIT=$which python3 -m warp_sdf.cli bench kernels \
    --device cuda --threads 16 --ops ${AB_OPS:-transform,collision_fused,goal_fused,contact_fused} --batches-2d 1024 \
    --batches-3d 64 --min-time 0.3 --json "$OUT/ab_$which.json" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/ab_$which.txt"
done
