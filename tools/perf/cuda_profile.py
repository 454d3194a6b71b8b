"""Where a fused functional's call spends its time on CUDA: wall time, GPU kernel time, host hot spots.

Usage (device machine, after the Warp wheel is installed; see scripts/gpu_run.sh):
    python3 tools/perf/cuda_profile.py [OUT_DIR]

For the benchmark's target cases (2D 140x140 batch 1024, 3D 64^3 batch 64; fused
collision / goal / contact forward+backward with respect to both poses; dense transform
forward) it prints the synced wall time per call (min of repeats), the summed CUDA
kernel time per call from torch.profiler (device busy time), their gap (host-bound
time), and the top host functions of cProfile. Nothing asserts on time.
"""

from __future__ import annotations

import cProfile
import io
import pstats
import sys
import time

import torch


def main(out_dir: str | None = None) -> None:
    import warp_sdf as ws
    from warp_sdf import reference as ref

    dev = torch.device("cuda")
    lines = []

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    for shape, B in (((140, 140), 1024), ((64, 64, 64), 64)):
        inp = ref.make_inputs(shape, batch=(B,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
        a = 4.0 / min(inp.grid.spacing)
        for op in ("collision", "goal", "contact", "transform"):
            q1 = inp.q1.detach().clone().requires_grad_(op != "transform")
            q2 = inp.q2.detach().clone().requires_grad_(True)
            if op == "transform":
                def call():
                    with torch.no_grad():
                        ws.transform(inp.phi1, inp.grid, q1)
            else:
                fun = getattr(ws, op)
                kw = {} if op == "contact" else {"sharpness": a}

                def call(fun=fun, kw=kw):
                    q1.grad = q2.grad = None
                    fun(inp.phi1, inp.phi2, inp.grid, q1=q1, q2=q2, **kw).sum().backward()
            for _ in range(3):
                call()
            torch.cuda.synchronize()
            walls = []
            for _ in range(20):
                t0 = time.perf_counter()
                call()
                torch.cuda.synchronize()
                walls.append(time.perf_counter() - t0)
            wall = min(walls) * 1e3
            # device busy time per call
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                for _ in range(10):
                    call()
                torch.cuda.synchronize()
            kern = {}
            for e in prof.key_averages():
                t = getattr(e, "device_time_total", None)
                if t is None:
                    t = getattr(e, "cuda_time_total", 0.0)
                if t and e.device_type.name == "CUDA":
                    kern[e.key] = t / 10 / 1e3
            gpu = sum(kern.values())
            say(f"{len(shape)}D {shape} B={B} {op:9s}: wall {wall:7.3f} ms, GPU kernels {gpu:7.3f} ms, host-bound {wall - gpu:7.3f} ms")
            for k, v in sorted(kern.items(), key=lambda kv: -kv[1])[:8]:
                say(f"      {v:8.4f} ms  {k[:100]}")
            # host hot spots
            pr = cProfile.Profile()
            pr.enable()
            for _ in range(20):
                call()
            torch.cuda.synchronize()
            pr.disable()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(12)
            for ln in s.getvalue().splitlines():
                if ln.strip() and ("{" in ln or ".py" in ln) and "function calls" not in ln:
                    say("      host " + ln.strip()[:150])
    if out_dir:
        with open(f"{out_dir}/cuda_profile.txt", "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
