"""Launch shapes of the corner-quad transform kernel on CUDA: quad layout x lane order x run length x block size.

Usage (device machine, Warp installed; see gpu_run.sh): python3 scripts/transform_sweep.py [OUT_DIR]

Times ``kernels.sdf_ops.transform_quads_kernel`` (what ``transform`` runs for large float32
batches) on the benchmark's inputs, 3D 64^3 batch 64 and 2D 140x140 batch 1024, with CUDA
events around 20 back-to-back launches, for each quad layout (node order, 2 x 2 x 2 bricks),
lane order (``run_start``), run length and block size, at the benchmark's random poses and
(3D) at the identity and at rotations about one axis; next to it, the same output written by
``torch.fill_`` (a write floor) and the device copy the benchmark's targets are ratios of
(``bench_kernels.copy_bandwidth_gbps``). Prints a table and writes ``transform_sweep.json``.
"""

from __future__ import annotations

import itertools
import json
import sys

import torch
import warp as wp


def _events_ms(fn, repeats=20):
    fn()
    torch.cuda.synchronize()
    start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(repeats):
        fn()
    stop.record()
    stop.synchronize()
    return start.elapsed_time(stop) / repeats


def main(out_dir=None):
    from warp_sdf import _warp, ops
    from warp_sdf import reference as ref
    from warp_sdf.bench_kernels import copy_bandwidth_gbps

    dev = torch.device("cuda")
    K = _warp.kernels()
    wdev = _warp.wp_device(dev)
    stream = _warp._stream(dev)
    copy = copy_bandwidth_gbps(dev)
    print(f"{torch.cuda.get_device_name(dev)}: device copy {copy:.0f} GB/s (read + write)")
    rows_out = []
    bounded = {}
    for shape, B in (((64, 64, 64), 64), ((140, 140), 1024)):
        inp = ref.make_inputs(shape, batch=(B,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
        _, rows, idx, _, pose, check, dims, geo_t, quads = ops._transform_operands(inp.phi1, inp.grid, inp.q1)
        check()
        qs = {layout: ops._quads(rows, dims, layout) for layout in ((0, 1) if len(shape) == 3 else (0,))}
        out = torch.empty((B, rows.shape[1]), device=dev)
        nbytes = (rows.numel() + out.numel()) * 4
        name = "x".join(map(str, shape)) + f" b{B}"
        fill = _events_ms(lambda: out.fill_(1.0))
        print(f"{name}: torch fill_ of the output {fill:.4f} ms; 25% of copy is {nbytes / (0.25 * copy * 1e9) * 1e3:.4f} ms")
        rows_out.append({"case": name, "variant": "fill", "ms": fill})
        args = [None, wp.from_torch(idx.detach()), None, wp.from_torch(geo_t.detach()), wp.vec3i(*dims), None]
        wout = wp.from_torch(out)
        poses = {"random": pose}
        if len(shape) == 3:  # internal pose rows: [R (3x3, row-major), r]
            for name_p, axis in (("identity", None), ("about axis 0", 0), ("about axis 2", 2)):
                p = pose.clone()
                R = torch.eye(3, device=dev)
                if axis is not None:
                    c, s_ = 0.6, 0.8
                    a, b_ = [x for x in range(3) if x != axis]
                    R[a, a], R[a, b_], R[b_, a], R[b_, b_] = c, -s_, s_, c
                p[:, :9] = R.reshape(1, 9)
                poses[name_p] = p
        expected = {}
        # (pose, layout, lanes, run, block, min blocks per SM in __launch_bounds__ or 0)
        configs = [("random", lay, lanes, r_, b, 0)
                   for lay, lanes, r_, b in itertools.product(qs, (0, 1), (16, 32), (64, 128))]
        configs += [(p, lay, lanes, 16, 128, 0) for p in poses if p != "random" for lay in qs for lanes in (0, 1)]
        if len(shape) == 3:
            configs += [("random", 1, 1, 16, 128, m) for m in (8, 10, 12, 16)]
            configs += [("random", 1, 1, 16, 64, m) for m in (16, 20, 24)]
        for which, layout, lanes, run, block, min_blocks in configs:
            kernel = K.transform_quads_kernel
            if min_blocks:  # the same kernel compiled under __launch_bounds__(block, min_blocks)
                key = (block, min_blocks)
                if key not in bounded:
                    bounded[key] = wp.kernel(K.transform_quads_kernel.func, enable_backward=False, module="unique",
                                             launch_bounds=key)
                kernel = bounded[key]
            per_item = K.transform_threads(dims, run)
            args[0] = wp.from_torch(qs[layout].t.view(-1).detach())
            args[2] = wp.from_torch(poses[which].detach())
            args[5] = layout

            def launch():
                wp.launch(kernel, (B * per_item,), args + [run, lanes, per_item, wout], device=wdev,
                          stream=stream, block_dim=block)

            out.fill_(float("nan"))
            launch()
            torch.cuda.synchronize()
            if which not in expected:
                expected[which] = out.clone()
            diff = float((out - expected[which]).abs().max())  # NaN: a node missed
            ms = _events_ms(launch)
            share = nbytes / (ms * 1e-3) / 1e9 / copy
            print(f"{name}: {which:12s} quads {'bricks' if layout else 'rows  '} lanes {lanes} run {run:2d} block {block:3d}"
                  f" bounds {min_blocks:2d}  {ms:.4f} ms  "
                  f"{100 * share:5.1f}% of copy  (max |diff| to the first {diff:.1e})", flush=True)
            rows_out.append({"case": name, "pose": which, "layout": layout, "lanes": lanes, "run": run, "block": block,
                             "min_blocks_per_sm": min_blocks, "ms": ms,
                             "share_of_copy": share, "max_diff_to_first": diff})
    if out_dir:
        with open(f"{out_dir}/transform_sweep.json", "w") as f:
            json.dump({"gpu": torch.cuda.get_device_name(dev), "copy_gbps": copy, "rows": rows_out}, f, indent=1)


if __name__ == "__main__":
    wp.config.quiet = True
    main(*sys.argv[1:])
