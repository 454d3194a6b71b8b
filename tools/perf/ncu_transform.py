"""Launch the production transform kernel a few times for Nsight Compute (device machine).

Usage: ncu -k regex:transform_quads --launch-skip 2 --launch-count 2 --section ... \\
           python3 tools/perf/ncu_transform.py
(``bash scripts/gpu_run.sh ncu`` runs it so.) Launches the corner-quad kernel that
``transform`` runs on the benchmark's 3D 64^3 batch-64 inputs: two warm-up launches, then
one at the benchmark's random poses and one at the identity.
"""

from __future__ import annotations

import torch


def main():
    from warp_sdf import reference as ref
    from warp_sdf._bench_api import transform_case

    dev = torch.device("cuda")
    inp = ref.make_inputs((64, 64, 64), batch=(64,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
    case = transform_case(inp.phi1, inp.grid, inp.q1).with_quads()
    out = case.new_out()
    ident = torch.zeros_like(case.pose)
    ident[:, [0, 4, 8]] = 1.0
    for p in (case.pose, case.pose, case.pose, ident):
        case.launch(out, pose=p)
    torch.cuda.synchronize()


if __name__ == "__main__":
    main()
