"""Unit host costs on a device: what one launch, one small torch op, one sync and one autograd
backward cost, so that a fused call's wall time can be read as a count of such steps.

Usage: python3 tools/perf/host_probe.py [cuda|cpu] [OUT_DIR]

Each line is the synced wall time of N back-to-back repetitions divided by N (min over
5 tries). Nothing asserts on time.
"""

from __future__ import annotations

import sys
import time

import torch


def per_call_us(fn, device, n=200):
    best = float("inf")
    for _ in range(5):
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main(dev="cuda", out_dir=None):
    import warp_sdf as ws
    from warp_sdf import reference as ref
    from warp_sdf._bench_api import pose_kernel_launcher

    device = torch.device(dev)
    lines = []

    def say(s):
        print(s, flush=True)
        lines.append(s)

    q = torch.zeros((1024, 3), device=device)
    q[:, 2] = 0.3
    flags = torch.zeros(2, dtype=torch.int32, device=device)
    small = torch.ones(16, device=device)
    say(f"device {dev}: {torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'}")
    say(f"  warp launch (pose_matrix, B=1024)   {per_call_us(pose_kernel_launcher(q), device):8.1f} us")
    say(f"  torch.empty (16)                    {per_call_us(lambda: torch.empty(16, device=device), device):8.1f} us")
    say(f"  torch.zeros (16)                    {per_call_us(lambda: torch.zeros(16, device=device), device):8.1f} us")
    say(f"  torch add (16)                      {per_call_us(lambda: small + small, device):8.1f} us")
    say(f"  tensor.sum(dim) (1024x140x25)       {per_call_us(lambda: torch.empty((1024, 140, 25), device=device).sum(dim=1), device):8.1f} us")
    say(f"  tolist of 2 ints (sync)             {per_call_us(lambda: flags.tolist(), device):8.1f} us")
    say(f"  current_stream                      {per_call_us(lambda: torch.cuda.current_stream(device) if device.type == 'cuda' else None, device):8.1f} us")
    leaf = torch.ones(16, device=device, requires_grad=True)
    say(f"  autograd (leaf*2).sum().backward()  {per_call_us(lambda: (leaf * 2).sum().backward(), device):8.1f} us")
    # the fused calls, for the same host
    for shape, B in (((140, 140), 1024), ((64, 64, 64), 64)):
        inp = ref.make_inputs(shape, batch=(B,), phi_batch=(), seed=0, dtype=torch.float32, device=device)
        a = 4.0 / min(inp.grid.spacing)
        q1 = inp.q1.detach().clone().requires_grad_(True)
        q2 = inp.q2.detach().clone().requires_grad_(True)
        for name in ("collision", "goal", "contact"):
            fun = getattr(ws, name)
            kw = {} if name == "contact" else {"sharpness": a}

            def fwd(fun=fun, kw=kw):
                with torch.no_grad():
                    fun(inp.phi1, inp.phi2, inp.grid, q1=q1, q2=q2, **kw)

            def fb(fun=fun, kw=kw):
                q1.grad = q2.grad = None
                fun(inp.phi1, inp.phi2, inp.grid, q1=q1, q2=q2, **kw).sum().backward()

            say(f"  {name:9s} {len(shape)}D B={B:5d} fwd {per_call_us(fwd, device, 20):8.1f} us  f+b {per_call_us(fb, device, 20):8.1f} us")
        with torch.no_grad():
            t = per_call_us(lambda: ws.transform(inp.phi1, inp.grid, inp.q1), device, 20)
        say(f"  transform {len(shape)}D B={B:5d} fwd {t:8.1f} us")
    if out_dir:
        with open(f"{out_dir}/host_probe_{dev}.txt", "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "cuda", sys.argv[2] if len(sys.argv) > 2 else None)
