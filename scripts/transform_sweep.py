"""Launch shapes of the corner-quad transform kernel on CUDA: run length x block size, per pose kind.

Usage (device machine, Warp installed; see gpu_run.sh): [SWEEP_LEAN=1] python3 scripts/transform_sweep.py [OUT_DIR]

Times ``kernels.sdf_ops.transform_quads_kernel`` (what ``transform`` runs for large float32
batches) on the benchmark's inputs, 3D 64^3 batch 64 and 2D 140x140 batch 1024, with CUDA
events around 20 back-to-back launches, for several run lengths and block sizes, at the
benchmark's random poses and (3D) at the identity and at rotations about one axis; next to
it, the same output written by ``torch.fill_`` (a write floor) and the device copy the
benchmark's targets are ratios of (``bench_kernels.copy_bandwidth_gbps``). Prints a table and
writes ``transform_sweep.json``. Then, at the production run and block, the same kernel built
with other Warp kernel options (grid-stride loop on, register caps; ``OPTION_VARIANTS``),
against the production build in the same run. (The layouts and lane orders this chose between, node-order
quads and rows of 8 lanes, were measured with this script's version at 13708d6:
docs/benchmarks.md.)
"""

from __future__ import annotations

import itertools
import json
import os
import sys

import torch
import warp as wp


def _axis_rotations(pose):
    """Internal pose rows [R (3x3, row-major), r] of the identity and of 53-degree turns about
    axis 0 and axis 2, with the translations of ``pose``."""
    out = {}
    for name, axis in (("identity", None), ("about axis 0", 0), ("about axis 2", 2)):
        p = pose.clone()
        R = torch.eye(3, device=pose.device, dtype=pose.dtype)
        if axis is not None:
            a, b = [x for x in range(3) if x != axis]
            R[a, a], R[a, b], R[b, a], R[b, b] = 0.6, -0.8, 0.8, 0.6
        p[:, :9] = R.reshape(1, 9)
        out[name] = p
    return out


# Warp kernel options the production quad kernel is rebuilt with for the last table, on top
# of the production decorator's (grid_stride=False: 48 registers; with the loop, 64; 40 and
# 32 are register caps, with or without spills)
OPTION_VARIANTS = [
    {"grid_stride": True},
    {"cuda_max_registers": 40},
    {"launch_bounds": (128, 16)},
]


def checked_ms(launch, out, expected, key, nbytes, copy):
    """Run ``launch`` once into a NaN-filled ``out`` and compare it with ``expected[key]`` (the
    first result under that key, kept; NaN: a node missed), then time it with CUDA events:
    (ms, share of the device copy, max |diff| to the first)."""
    from warp_sdf.bench_kernels import events_ms

    out.fill_(float("nan"))
    launch()
    torch.cuda.synchronize()
    if key not in expected:
        expected[key] = out.clone()
    diff = float((out - expected[key]).abs().max())
    ms = events_ms(launch)
    return ms, nbytes / (ms * 1e-3) / 1e9 / copy, diff


def option_variants(K, cases, copy):
    """Time the production quad kernel and its rebuilds with OPTION_VARIANTS on ``cases``
    (name -> (launch, out, nbytes)); every variant must give the production result exactly."""
    rows = []
    prod = K.transform_quads_kernel
    builds = [("production", prod)]
    for opts in OPTION_VARIANTS:
        full = {"grid_stride": prod.options.get("grid_stride"), **opts}
        builds.append((repr(opts), wp.kernel(enable_backward=False, module="unique", **full)(prod.func)))
    expected = {}
    try:
        for label, kernel in builds:
            K.transform_quads_kernel = kernel
            for name, (launch, out, nbytes) in cases.items():
                ms, share, diff = checked_ms(launch, out, expected, name, nbytes, copy)
                print(f"{name}: {label:34s} {ms:.4f} ms  {100 * share:5.1f}% of copy  (max |diff| {diff:.1e})",
                      flush=True)
                rows.append({"case": name, "options": label, "ms": ms, "share_of_copy": share, "max_diff": diff})
    finally:
        K.transform_quads_kernel = prod
    return rows


def main(out_dir=None):
    from warp_sdf import _warp, ops
    from warp_sdf import reference as ref
    from warp_sdf.bench_kernels import copy_bandwidth_gbps, events_ms

    dev = torch.device("cuda")
    K = _warp.kernels()
    copy = copy_bandwidth_gbps(dev)
    print(f"{torch.cuda.get_device_name(dev)}: device copy {copy:.0f} GB/s (read + write)")
    rows_out = []
    prod_cases = {}
    for shape, B in (((64, 64, 64), 64), ((140, 140), 1024)):
        inp = ref.make_inputs(shape, batch=(B,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
        _, rows, idx, _, pose, check, dims, geo_t, quads = ops._transform_operands(inp.phi1, inp.grid, inp.q1)
        check()
        quads = ops._quads(rows, dims) if quads is None else quads
        out = torch.empty((B, rows.shape[1]), device=dev)
        nbytes = (rows.numel() + out.numel()) * 4
        name = "x".join(map(str, shape)) + f" b{B}"
        fill = events_ms(lambda: out.fill_(1.0))
        print(f"{name}: torch fill_ of the output {fill:.4f} ms; 25% of copy is "
              f"{nbytes / (0.25 * copy * 1e9) * 1e3:.4f} ms")
        rows_out.append({"case": name, "variant": "fill", "ms": fill})
        poses = {"random": pose, **(_axis_rotations(pose) if len(shape) == 3 else {})}
        configs = [("random", r, b) for r, b in itertools.product((8, 16, 32), (64, 128, 256))]
        if os.environ.get("SWEEP_LEAN"):  # the production shape only (short device time)
            configs = [("random", ops.transform_run("cuda", dims), ops.TRANSFORM_BLOCK["cuda"])]
        configs += [(p, 16, 128) for p in poses if p != "random"]
        expected = {}
        saved = dict(ops.TRANSFORM_BLOCK)
        try:
            for which, run, block in configs:
                ops.TRANSFORM_BLOCK["cuda"] = block

                def launch():
                    ops.transform_launch(rows, idx, poses[which], geo_t, dims, out, quads, run=run)

                ms, share, diff = checked_ms(launch, out, expected, which, nbytes, copy)
                print(f"{name}: {which:12s} run {run:2d} block {block:3d}  {ms:.4f} ms  {100 * share:5.1f}% of copy"
                      f"  (max |diff| to the first {diff:.1e})", flush=True)
                rows_out.append({"case": name, "pose": which, "run": run, "block": block, "ms": ms,
                                 "share_of_copy": share, "max_diff_to_first": diff})
        finally:
            ops.TRANSFORM_BLOCK.update(saved)
        prod_cases[name] = ((lambda rows=rows, idx=idx, pose=pose, geo_t=geo_t, dims=dims, out=out, quads=quads:
                             ops.transform_launch(rows, idx, pose, geo_t, dims, out, quads)), out, nbytes)
        # the production quad kernel against the scalar kernel (no quads), which the tests
        # hold to the float64 reference
        scalar = torch.empty_like(out)
        ops.transform_launch(rows, idx, pose, geo_t, dims, scalar)
        prod_cases[name][0]()
        torch.cuda.synchronize()
        vs = float((out - scalar).abs().max())
        print(f"{name}: production quads vs the scalar kernel: max |diff| {vs:.1e}")
        rows_out.append({"case": name, "variant": "quads vs scalar", "max_diff": vs})
    rows_out += option_variants(K, prod_cases, copy)
    if out_dir:
        with open(f"{out_dir}/transform_sweep.json", "w") as f:
            json.dump({"gpu": torch.cuda.get_device_name(dev), "copy_gbps": copy, "rows": rows_out}, f, indent=1)


if __name__ == "__main__":
    wp.config.quiet = True
    main(*sys.argv[1:])
