#!/usr/bin/env bash
# The CUDA checks and benchmark, run on the device machine after the Warp wheel is in /root/w.
# Usage there: bash scripts/gpu_run.sh   (writes into $OUT)
set -u
R=$PWD
cd /root/w && { [ -f "$(cat NAME)" ] || cat part-* > "$(cat NAME)"; } && python3 -m pip install -q --no-index --no-deps --target /root/site "$(cat NAME)" 2>&1 | tail -1
python3 -m pip install -q --no-index --no-deps --target /root/site /root/w/trimesh-*.whl 2>&1 | tail -1
cd "$R" && python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /root/site --upgrade . 2>&1 | tail -1
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
cd /tmp
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
python3 "$R/scripts/cuda_check.py" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/cuda_check.txt"
python3 -m warp_sdf.cli bench kernels --device cuda --threads 16 --json "$OUT/bench_cuda.json" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/bench_cuda.txt"
cp -r "$R/tests" /tmp/tests_gpu && cd /tmp/tests_gpu && python3 -m pytest -q -x -k cuda test_transform.py test_functionals.py test_errors.py test_optimise.py -p no:cacheprovider 2>&1 | tail -5 | tee "$OUT/pytest_cuda.txt"
