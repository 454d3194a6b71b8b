"""Launch the production transform kernel a few times for Nsight Compute (device machine).

Usage: ncu -k regex:transform_quads --launch-skip 2 --launch-count 2 --section ... \\
           python3 scripts/ncu_transform.py
Runs ``ops.transform_launch`` (corner quads) on the benchmark's 3D 64^3 batch-64 inputs: two
warm-up launches, then one at the benchmark's random poses and one at the identity.
"""

from __future__ import annotations

import torch


def main():
    from warp_sdf import ops
    from warp_sdf import reference as ref

    dev = torch.device("cuda")
    inp = ref.make_inputs((64, 64, 64), batch=(64,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
    _, rows, idx, _, pose, check, dims, geo_t, quads = ops._transform_operands(inp.phi1, inp.grid, inp.q1)
    check()
    quads = ops._quads(rows, dims) if quads is None else quads
    out = torch.empty((64, rows.shape[1]), device=dev)
    ident = torch.zeros_like(pose)
    ident[:, [0, 4, 8]] = 1.0
    for p in (pose, pose, pose, ident):
        ops.transform_launch(rows, idx, p, geo_t, dims, out, quads)
    torch.cuda.synchronize()


if __name__ == "__main__":
    main()
