"""Where the dense transform kernel's time goes on CUDA: the production kernel against stripped variants.

Usage (device machine, Warp installed; see gpu_run.sh): python3 scripts/transform_probe.py [OUT_DIR]

3D 64^3, batch 64, float32 (16.8 M outputs, 67 MB written). Kernel time from CUDA
events around 20 back-to-back launches of each variant:

- write: ``out[b, n] = 1`` (the launch and the writes alone);
- copy: ``out[b, n] = phi[n]`` (plus a coalesced read);
- gather: the trilinear gather at the rotated point, scalar float32 arguments (no
  ``geo`` array, no out-of-grid extension, no tiling); gather_tiled: the same over
  4 x 8 x 8 output tiles (the production kernel's tiling before
  it walked runs); gather_identity: the same at the
  identity pose (neighbouring outputs read neighbouring nodes: the rotation's cost
  to locality); math_only: its arithmetic with no loads (compute + writes);
- quad_rowmajor / quad_bricked: the source repacked (make_quads) so that each node
  holds its four (j, k) cell corners as one vec4, row-major or in 4 x 4 x 4 bricks:
  two 16-byte loads per point instead of eight 4-byte ones (quad128_*: the same with
  explicit float4 loads, ``transform_probe_native.py``);
- tex_point8: eight point-filtered fetches from a CUDA 3D texture (exact values, the
  texture cache's 3D-local layout); tex_linear: one hardware-trilinear fetch
  (approximate: 8-bit interpolation weights; its max |diff| shows by how much);
- production_run<R> / production_quads_run<R>: ``ops.transform_launch`` (the kernel
  ``transform`` runs), R output nodes per thread, scalar loads or corner quads;
  production_call: the whole ``transform`` call.
"""

from __future__ import annotations

import sys

import torch
import warp as wp

from warp_sdf.kernels.sdf_ops import quads_trilerp as K_quads_trilerp


@wp.kernel
def write_k(out: wp.array2d(dtype=float)):
    b, n = wp.tid()
    out[b, n] = 1.0


@wp.kernel
def copy_k(phi: wp.array2d(dtype=float), out: wp.array2d(dtype=float)):
    b, n = wp.tid()
    out[b, n] = phi[0, n]


@wp.kernel
def gather_k(phi: wp.array2d(dtype=float), pose: wp.array2d(dtype=float), lo: float, h: float, m: int,
             out: wp.array2d(dtype=float)):
    b, n = wp.tid()
    k = n % m
    j = (n // m) % m
    i = n // (m * m)
    x0 = lo + h * float(i) - pose[b, 9]
    x1 = lo + h * float(j) - pose[b, 10]
    x2 = lo + h * float(k) - pose[b, 11]
    p0 = pose[b, 0] * x0 + pose[b, 3] * x1 + pose[b, 6] * x2
    p1 = pose[b, 1] * x0 + pose[b, 4] * x1 + pose[b, 7] * x2
    p2 = pose[b, 2] * x0 + pose[b, 5] * x1 + pose[b, 8] * x2
    u0 = wp.clamp((p0 - lo) / h, 0.0, float(m - 1) - 1e-3)
    u1 = wp.clamp((p1 - lo) / h, 0.0, float(m - 1) - 1e-3)
    u2 = wp.clamp((p2 - lo) / h, 0.0, float(m - 1) - 1e-3)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    f0 = u0 - float(a)
    f1 = u1 - float(c)
    f2 = u2 - float(e)
    base = (a * m + c) * m + e
    s1 = m
    s0 = m * m
    v000 = phi[0, base]
    v001 = phi[0, base + 1]
    v010 = phi[0, base + s1]
    v011 = phi[0, base + s1 + 1]
    v100 = phi[0, base + s0]
    v101 = phi[0, base + s0 + 1]
    v110 = phi[0, base + s0 + s1]
    v111 = phi[0, base + s0 + s1 + 1]
    a00 = v000 + f2 * (v001 - v000)
    a01 = v010 + f2 * (v011 - v010)
    a10 = v100 + f2 * (v101 - v100)
    a11 = v110 + f2 * (v111 - v110)
    b0 = a00 + f1 * (a01 - a00)
    b1 = a10 + f1 * (a11 - a10)
    out[b, n] = b0 + f0 * (b1 - b0)


@wp.func
def tiled_point(b: int, t: int, pose: wp.array2d(dtype=float), lo: float, h: float, m: int):
    """Output node (4 x 8 x 8 tiles, one node per thread) and its rotated point in cell units."""
    nt = (m + 7) // 8
    tile = t // 256
    r = t % 256
    i = (tile // (nt * nt)) * 4 + r // 64
    j = ((tile // nt) % nt) * 8 + (r // 8) % 8
    k = (tile % nt) * 8 + r % 8
    x0 = lo + h * float(i) - pose[b, 9]
    x1 = lo + h * float(j) - pose[b, 10]
    x2 = lo + h * float(k) - pose[b, 11]
    p0 = pose[b, 0] * x0 + pose[b, 3] * x1 + pose[b, 6] * x2
    p1 = pose[b, 1] * x0 + pose[b, 4] * x1 + pose[b, 7] * x2
    p2 = pose[b, 2] * x0 + pose[b, 5] * x1 + pose[b, 8] * x2
    u0 = wp.clamp((p0 - lo) / h, 0.0, float(m - 1) - 1e-3)
    u1 = wp.clamp((p1 - lo) / h, 0.0, float(m - 1) - 1e-3)
    u2 = wp.clamp((p2 - lo) / h, 0.0, float(m - 1) - 1e-3)
    return (i * m + j) * m + k, u0, u1, u2


@wp.kernel
def gather_tiled_k(phi: wp.array2d(dtype=float), pose: wp.array2d(dtype=float), lo: float, h: float, m: int,
                   out: wp.array2d(dtype=float)):
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    base = (a * m + c) * m + e
    s0 = m * m
    lo4 = wp.vec4(phi[0, base], phi[0, base + 1], phi[0, base + m], phi[0, base + m + 1])
    hi4 = wp.vec4(phi[0, base + s0], phi[0, base + s0 + 1], phi[0, base + s0 + m], phi[0, base + s0 + m + 1])
    out[b, n] = K_quads_trilerp(lo4, hi4, u0 - float(a), u1 - float(c), u2 - float(e))


@wp.kernel
def math_only_k(pose: wp.array2d(dtype=float), lo: float, h: float, m: int, out: wp.array2d(dtype=float)):
    """gather_tiled_k's index and interpolation arithmetic on constant corner values: no loads."""
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    base = float((a * m + c) * m + e)
    lo4 = wp.vec4(base, base + 1.0, base + 2.0, base + 3.0)
    hi4 = wp.vec4(base + 4.0, base + 5.0, base + 6.0, base + 7.0)
    out[b, n] = K_quads_trilerp(lo4, hi4, u0 - float(a), u1 - float(c), u2 - float(e))


@wp.kernel
def make_quads_k(phi: wp.array2d(dtype=float), m: int, brick: int, quads: wp.array(dtype=wp.vec4)):
    """quads[node] = (phi[n], phi[n + 1], phi[n + m], phi[n + m + 1]) (clamped at the far faces), stored
    row-major (brick 0) or in 4 x 4 x 4 bricks (brick 1)."""
    n = wp.tid()
    k = n % m
    j = (n // m) % m
    i = n // (m * m)
    k1 = wp.min(k + 1, m - 1)
    j1 = wp.min(j + 1, m - 1)
    q = wp.vec4(phi[0, n], phi[0, (i * m + j) * m + k1], phi[0, (i * m + j1) * m + k], phi[0, (i * m + j1) * m + k1])
    quads[quad_index(i, j, k, m, brick)] = q


@wp.func
def quad_index(i: int, j: int, k: int, m: int, brick: int):
    if brick == 0:
        return (i * m + j) * m + k
    nb = m // 4
    return (((i // 4) * nb + j // 4) * nb + k // 4) * 64 + ((i % 4) * 4 + j % 4) * 4 + k % 4


@wp.kernel
def gather_quad_k(quads: wp.array(dtype=wp.vec4), brick: int, pose: wp.array2d(dtype=float), lo: float, h: float,
                  m: int, out: wp.array2d(dtype=float)):
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    lo4 = quads[quad_index(a, c, e, m, brick)]
    hi4 = quads[quad_index(a + 1, c, e, m, brick)]
    out[b, n] = K_quads_trilerp(lo4, hi4, u0 - float(a), u1 - float(c), u2 - float(e))

# the production run helpers, for run_math_only_k
from warp_sdf.kernels.sdf_ops import outside_distance as K_outside_distance  # noqa: E402
from warp_sdf.kernels.sdf_ops import run_cell as K_run_cell  # noqa: E402
from warp_sdf.kernels.sdf_ops import run_setup as K_run_setup  # noqa: E402


@wp.kernel
def run_math_only_k(pose: wp.array2d(dtype=float), geo: wp.array(dtype=float), dims: wp.vec3i, run: int,
                    per_item: int, rcp: wp.vec3d, out: wp.array2d(dtype=float)):
    """The production run kernel (3D) with its eight loads replaced by values made from the
    cell index: its arithmetic, index math and stores, no gathers."""
    b, count, n, nstep, u, d = K_run_setup(wp.tid(), per_item, rcp, dims, run, pose, geo)
    for s in range(count):
        base, f, e = K_run_cell(u, d, s, dims)
        v = float(base)
        a00 = v + f[2]
        a01 = v + 2.0 * f[2]
        a10 = v - f[2]
        a11 = v + 3.0 * f[2]
        b0 = a00 + f[1] * (a01 - a00)
        b1 = a10 + f[1] * (a11 - a10)
        out[b, n + s * nstep] = K_outside_distance(b0 + f[0] * (b1 - b0), e[0], e[1], e[2],
                                                   wp.vec3(geo[3], geo[4], geo[5]))


def main(out_dir=None):
    from warp_sdf import _warp, ops
    from warp_sdf import reference as ref
    from warp_sdf.bench_kernels import events_ms

    dev = torch.device("cuda")
    inp = ref.make_inputs((64, 64, 64), batch=(64,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
    grid = inp.grid
    B, N = 64, grid.node_count
    _, rows, idx, _, pose, check, dims, geo_t, _ = ops._transform_operands(inp.phi1, grid, inp.q1)
    check()
    out = torch.empty((B, N), device=dev)
    wdev = _warp.wp_device(dev)
    stream = _warp._stream(dev)
    K = _warp.kernels()
    lo, h = float(grid.lo[0]), float(grid.spacing[0])

    def arr(t):
        return wp.from_torch(t.detach())

    o, r, p = arr(out), arr(rows), arr(pose)
    quads = [wp.empty(N, dtype=wp.vec4, device=wdev) for _ in range(2)]
    for brick in (0, 1):
        wp.launch(make_quads_k, N, [r, 64, brick, quads[brick]], device=wdev, stream=stream)
    T = N  # the probe kernels' own 4 x 8 x 8 tiling (tiled_point): one thread per node at 64^3
    ident = torch.zeros((B, 12), device=dev)
    ident[:, [0, 4, 8]] = 1.0
    p_id = arr(ident)
    qflat = [wp.array(ptr=qd.ptr, shape=(4 * N,), dtype=float, device=wdev) for qd in quads]
    try:
        sys.path.insert(0, __import__("os").path.dirname(__file__))
        from transform_probe_native import gather_quad128_k, tex_linear_k, tex_point8_k, textures
        tex_lin, tex_pt = textures(rows[0].reshape(64, 64, 64).cpu().numpy(), wdev)
    except Exception as e:  # pragma: no cover - diagnostic script
        print("native / texture variants unavailable:", e)
        gather_quad128_k = None
    variants = {
        "write": lambda: wp.launch(write_k, (B, N), [o], device=wdev, stream=stream),
        "copy": lambda: wp.launch(copy_k, (B, N), [r, o], device=wdev, stream=stream),
        "gather": lambda: wp.launch(gather_k, (B, N), [r, p, lo, h, 64, o], device=wdev, stream=stream),
        "math_only": lambda: wp.launch(math_only_k, (B, T), [p, lo, h, 64, o], device=wdev, stream=stream),
        "gather_identity": lambda: wp.launch(gather_tiled_k, (B, T), [r, p_id, lo, h, 64, o], device=wdev,
                                             stream=stream),
        "gather_tiled": lambda: wp.launch(gather_tiled_k, (B, T), [r, p, lo, h, 64, o], device=wdev, stream=stream),
        "make_quads": lambda: wp.launch(make_quads_k, N, [r, 64, 0, quads[0]], device=wdev, stream=stream),
        "quad_rowmajor": lambda: wp.launch(gather_quad_k, (B, T), [quads[0], 0, p, lo, h, 64, o], device=wdev,
                                           stream=stream),
        "quad_bricked": lambda: wp.launch(gather_quad_k, (B, T), [quads[1], 1, p, lo, h, 64, o], device=wdev,
                                          stream=stream),
    }
    pq = ops._quads(rows, dims)
    for run in (1, 2, 4, 8, 16):
        variants[f"production_run{run}"] = (lambda run=run: ops.transform_launch(rows, idx, pose, geo_t, dims, out,
                                                                                 run=run))
    for run in (4, 8, 16):
        variants[f"production_quads_run{run}"] = (lambda run=run: ops.transform_launch(rows, idx, pose, geo_t, dims,
                                                                                       out, pq, run=run))
    variants["production_call"] = lambda: ops.transform(inp.phi1, grid, inp.q1)
    pid = ident.to(pose.dtype)
    variants["production_run8_identity"] = lambda: ops.transform_launch(rows, idx, pid, geo_t, dims, out, run=8)
    per8 = K.transform_threads(dims, 8)
    rcp8 = wp.vec3d(*K.transform_rcp(dims, per8))
    variants["production_run8_math_only"] = lambda: wp.launch(run_math_only_k, B * per8, [p, arr(geo_t), wp.vec3i(*dims),
                                                                                            8, per8, rcp8, o], device=wdev,
                                                                                            stream=stream)
    inp2d = ref.make_inputs((140, 140), batch=(1024,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
    _, r2d, i2d, _, p2d, c2d, d2d, g2d, _ = ops._transform_operands(inp2d.phi1, inp2d.grid, inp2d.q1)
    c2d()
    out2d = torch.empty((1024, 140 * 140), device=dev)
    for run in (4, 8, 16):
        variants[f"production_2d_b1024_run{run}"] = (lambda run=run: ops.transform_launch(
            r2d, i2d, p2d, g2d, d2d, out2d, run=run))
    if gather_quad128_k is not None:
        variants.update({
            "quad128_rowmajor": lambda: wp.launch(gather_quad128_k, (B, T), [qflat[0], 0, p, lo, h, 64, o], device=wdev,
                                                  stream=stream),
            "quad128_bricked": lambda: wp.launch(gather_quad128_k, (B, T), [qflat[1], 1, p, lo, h, 64, o], device=wdev,
                                                 stream=stream),
            "tex_linear": lambda: wp.launch(tex_linear_k, (B, T), [tex_lin, p, lo, h, 64, o], device=wdev, stream=stream),
            "tex_point8": lambda: wp.launch(tex_point8_k, (B, T), [tex_pt, p, lo, h, 64, o], device=wdev, stream=stream),
        })
    lines = []
    ref_out = None
    for name in ("gather_tiled", "quad_rowmajor", "quad_bricked", "quad128_rowmajor", "quad128_bricked", "tex_point8",
                 "tex_linear", "production_run8", "production_quads_run8"):
        if name not in variants:
            continue
        try:
            variants[name]()
        except Exception as e:  # pragma: no cover - a variant that fails to build is reported, not fatal
            print(f"{name}: failed ({e})", flush=True)
            del variants[name]
            continue
        torch.cuda.synchronize()
        if ref_out is None:
            ref_out = out.clone()
        else:
            line = f"{name:14s} max |diff| to gather_tiled: {float((out - ref_out).abs().max()):.2e}"
            print(line, flush=True)
            lines.append(line)
    for name, fn in variants.items():
        ms = events_ms(fn)
        written = out2d.numel() if name.startswith("production_2d") else out.numel()
        line = f"{name:10s} {ms:7.4f} ms  {written * 4 / (ms * 1e-3) / 1e9:7.1f} GB/s of writes"

        print(line, flush=True)
        lines.append(line)
    # host-time breakdown of one fused collision forward+backward, 2D 140x140 batch 1024
    import time

    inp2 = ref.make_inputs((140, 140), batch=(1024,), phi_batch=(), seed=0, dtype=torch.float32, device=dev)
    g2 = inp2.grid
    q1 = inp2.q1.detach().clone().requires_grad_(True)
    q2 = inp2.q2.detach().clone().requires_grad_(True)
    a = 4.0 / min(g2.spacing)

    def pair():
        return ops._Pair(inp2.phi1, inp2.phi2, g2, q1, q2, ("phi1", "phi2"))

    def boxes(pr):
        d = ops._CULL_Z / a
        return pr.cull(d, d, skip=d)

    def step(parts):
        t = [time.perf_counter()]
        pr = pair()
        t.append(time.perf_counter())
        box, cull = boxes(pr)
        t.append(time.perf_counter())
        v = ops._Integrate.apply(pr.rows1, pr.rows2, pr.q1, pr.q2, pr, box, cull, 0, a, g2.cell_volume)
        pr.check()
        t.append(time.perf_counter())
        v.sum().backward()
        t.append(time.perf_counter())
        torch.cuda.synchronize()
        t.append(time.perf_counter())
        for k in range(5):
            parts[k].append(t[k + 1] - t[k])

    parts = [[], [], [], [], []]
    for _ in range(5):
        step([[], [], [], [], []])
    for _ in range(30):
        q1.grad = q2.grad = None
        step(parts)
    for name, ts in zip(("_Pair (validate, pose kernel)", "culling boxes", "_Integrate forward, flag check",
                         "backward (sum + engine)", "sync at the end"), parts):
        if ts:
            line = f"fused collision 2D b1024 host: {name:45s} {1e3 * min(ts):7.3f} ms"
            print(line, flush=True)
            lines.append(line)
    if out_dir:
        with open(f"{out_dir}/transform_probe.txt", "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
