#!/usr/bin/env bash
# A/B of the CUDA targets on one device machine, in one call: an older tree against the working tree.
# Here:   rm -rf old_tree && mkdir old_tree && git archive <sha> | tar -x -C old_tree
#         (old_tree/ is git-ignored: name it in the run's carry, with .whl/c for the last wheel part)
# There:  bash scripts/gpu_run.sh tests   (installs Warp and the working tree into /root/site), then
#         bash scripts/gpu_ab.sh          (writes $OUT/ab_old.json, $OUT/ab_new.json and their tables)
set -u
R=$PWD
python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /root/oldsite "$R/old_tree" 2>&1 | tail -1
cd /tmp
for which in old new; do
  if [ $which = old ]; then PP=/root/oldsite:/root/site; else PP=/root/site; fi
  PYTHONPATH=$PP WARP_CACHE_PATH=/root/wcache_$which WARP_SDF_COMMIT=$which python3 -m warp_sdf.cli bench kernels \
    --device cuda --threads 16 --ops transform,collision_fused,goal_fused,contact_fused --batches-2d 1024 \
    --batches-3d 64 --min-time 0.3 --json "$OUT/ab_$which.json" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/ab_$which.txt"
done
