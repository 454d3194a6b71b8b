#!/usr/bin/env bash
# The CUDA checks, profile and benchmark, run on the device machine after the Warp wheel
# parts are in /root/w (../shared/scripts/split-warp-wheel.sh here, re-split into four parts
# as scripts/gpu_train.sh says, then carry .whl/a-d in four calls; .whl/d holds the other wheels).
# Usage there: [WARP_SDF_COMMIT=<sha>] bash scripts/gpu_run.sh [bench|tests|host|ncu|all]   (writes into $OUT;
# the copied tree has no .git, so pass the commit for the JSON by hand). The performance
# tools it calls are in tools/perf/ (tools/perf/README.md); tools/perf/gpu_ab.sh A/Bs an older tree after it.
set -u
R=$PWD
stage=${1:-all}
if [ ! -d /root/site/warp ]; then
  cd /root/w && { [ -f "$(cat NAME)" ] || cat part-* > "$(cat NAME)"; } && python3 -m pip install -q --no-index --no-deps --target /root/site "$(cat NAME)" 2>&1 | tail -1
  python3 -m pip install -q --no-index --no-deps --target /root/site /root/w/trimesh-*.whl /root/w/rtree-*.whl 2>&1 | tail -1
fi
cd "$R" && python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /root/site --upgrade . 2>&1 | tail -1
export PYTHONPATH=/root/site WARP_CACHE_PATH=/root/wcache PYTHONUNBUFFERED=1
cd /tmp
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
if [ "$stage" = bench ] || [ "$stage" = all ]; then
  python3 "$R/scripts/cuda_check.py" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/cuda_check.txt"
  python3 "$R/tools/perf/cuda_profile.py" "$OUT" 2>&1 | grep -v -i -E "warn|^Module" | tail -150
  WARP_SDF_COMMIT=${WARP_SDF_COMMIT:-unknown} python3 -m warp_sdf.cli bench kernels --device cuda --threads 16 --json "$OUT/bench_cuda.json" --markdown "$OUT/bench_cuda.md" 2>&1 | grep -v -i -E "warn|^Module" | tee "$OUT/bench_cuda.txt"
fi
if [ "$stage" = host ] || [ "$stage" = tests ]; then
  python3 "$R/tools/perf/host_probe.py" cuda "$OUT" 2>&1 | grep -v -i -E "warn|^Module"
fi
if [ "$stage" = ncu ]; then
  # Nsight Compute sections of the production quad kernel (random poses, then the identity),
  # and its SASS
  ncu -k regex:transform_quads --launch-skip 2 --launch-count 2 --section SpeedOfLight --section Occupancy \
    --section LaunchStats --section WarpStateStats --section MemoryWorkloadAnalysis --section SchedulerStats \
    --section InstructionStats python3 "$R/tools/perf/ncu_transform.py" > "$OUT/ncu.txt" 2>&1
  grep -v "^==PROF==" "$OUT/ncu.txt" | grep -E "transform_quads|Duration|Throughput|Registers Per|Achieved Occupancy|Theoretical Occupancy|Block Limit Reg|Issue Slots Busy|No Eligible|Warp Cycles Per Issued|L1/TEX Hit|L2 Hit|Executed Ipc A|Mem Busy|Max Bandwidth|ERR" | head -60
  cubin=$(grep -l transform_quads_kernel $(find /root/wcache -name "*.cubin") | head -1)  # its own module
  cuobjdump -sass "$cubin" | awk '/Function : /{p=/transform_quads/} p' > "$OUT/sass_quads.txt"; wc -l "$OUT/sass_quads.txt"
fi
if [ "$stage" = tests ] || [ "$stage" = all ]; then
  rm -rf /tmp/tests_gpu && cp -r "$R/tests" /tmp/tests_gpu && cd /tmp/tests_gpu && python3 -m pytest -q -k cuda test_transform.py test_functionals.py test_errors.py test_optimise.py test_sdf.py -p no:cacheprovider 2>&1 | tail -5 | tee "$OUT/pytest_cuda.txt"
  # the compiler-version-specific PTX checks (opt-in marker ptx: instruction counts, register ceiling)
  python3 -m pytest -q --run-ptx test_cuda_compile.py -p no:cacheprovider 2>&1 | tail -5 | tee "$OUT/pytest_ptx.txt"
fi
