"""CUDA path check: every op on cuda against the same op on the CPU (float64), values and gradients.

Run on a machine with a GPU: ``python scripts/cuda_check.py``. Prints the worst relative
difference per op and exits non-zero if any exceeds 1e-9 (float64).
"""

import sys

import torch

import warp_sdf as ws
from warp_sdf import reference as ref


def run_op(name, inp, device):
    g = inp.grid
    a = 4.0 / min(g.spacing)
    leaves = [t.detach().to(device).clone().requires_grad_(True) for t in (inp.phi1, inp.phi2, inp.q1, inp.q2)]
    p1, p2, q1, q2 = leaves
    if name == "transform":
        v = ws.transform(p1, g, q1).flatten(1).sum(1)
    elif name.endswith("_fused"):
        fn = getattr(ws, name.split("_")[0])
        kw = {} if name.startswith("contact") else {"sharpness": a}
        v = fn(p1, p2, g, q1=q1, q2=q2, **kw)
    else:
        fn = getattr(ws, name)
        kw = {} if name == "contact" else {"sharpness": a}
        v = fn(ws.transform(p1, g, q1), ws.transform(p2, g, q2), g, **kw)
    w = torch.linspace(1, 2, v.numel(), dtype=v.dtype, device=device).reshape(v.shape)
    (v * w).sum().backward()
    return [v.detach().cpu()] + [t.grad.detach().cpu() if t.grad is not None else torch.zeros(1) for t in leaves]


def main():
    assert torch.cuda.is_available(), "needs a GPU"
    worst = 0.0
    for shape, batch in (((60, 52), (5,)), ((24, 26, 22), (3,))):
        inp = ref.make_inputs(shape, batch=batch, phi_batch=(), seed=3, dtype=torch.float64)
        for name in ("transform", "collision", "goal", "contact", "collision_fused", "goal_fused", "contact_fused"):
            cpu = run_op(name, inp, "cpu")
            gpu = run_op(name, inp, "cuda")
            errs = [float((x - y).abs().max() / y.abs().max().clamp(min=1e-30)) for x, y in zip(gpu, cpu)]
            worst = max(worst, max(errs))
            print(f"{len(shape)}D {name:<16} rel diff value {errs[0]:.1e}  dphi1 {errs[1]:.1e}  dphi2 {errs[2]:.1e}  "
                  f"dq1 {errs[3]:.1e}  dq2 {errs[4]:.1e}")
    print(f"worst {worst:.1e}")
    return 0 if worst < 1e-9 else 1


if __name__ == "__main__":
    sys.exit(main())
