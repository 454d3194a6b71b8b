"""``warp-sdf bench kernels``: the Warp kernels against the plain-torch reference, side by side.

For each op (transform; collision, goal and contact, each unfused on dense
posed grids and fused with poses) and each size (2D 140x140 at batch 1, 64,
1024; 3D 64^3 at batch 1, 8, 64) it measures forward and forward+backward
milliseconds of the Warp path and of :mod:`warp_sdf.reference` in the same
run, their ratio, the rate in GB/s against the bytes the op must move, and,
for the fused ops, the relative difference between the fused (culled) value
and the full-grid value. Inputs come from :func:`warp_sdf.reference.make_inputs`
(one SDF per operand, a batch of poses: the planning case), in float32.

Gradients: transform, with respect to phi and q; unfused functionals, with
respect to both dense SDFs; fused functionals, with respect to both poses
(the planner's inner loop).

Timings are the minimum over repeats: on a shared machine the minimum is the least
noisy estimate of the cost. A measurement repeats its case (at least 3 times, for
``min_time`` seconds or ``max_repeats`` calls) until its timing is stable, the best
``STABLE_BEST`` repeats within ``STABLE_SPREAD`` of each other, or ``max_time`` seconds have
passed; a case with a measurement that never settled is marked "unstable (machine busy)"
in the table and ``"stable": false`` in the JSON. Progress (one step per case) goes to
stderr, the table to stdout. Nothing here asserts on time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field

import torch

__all__ = ["BenchKernelsConfig", "run_benchmark", "add_arguments", "run"]

SIZES = {
    "2d": ((140, 140), (1, 64, 1024)),
    "3d": ((64, 64, 64), (1, 8, 64)),
}
OPS = (
    "transform",
    "collision",
    "collision_fused",
    "goal",
    "goal_fused",
    "contact",
    "contact_fused",
)


@dataclass
class BenchKernelsConfig:
    device: str = "cpu"
    threads: int = 2  # torch intra-op threads for the reference (Warp's CPU kernels run on one core)
    ops: tuple = OPS
    dims: tuple = ("2d", "3d")
    batches: dict = field(default_factory=dict)  # override: {"2d": [1, 64], ...}
    min_time: float = 0.3  # seconds of repeats per measurement, once stable ...
    max_repeats: int = 20  # ... or this many repeats, once stable
    max_time: float = 3.0  # seconds after which an unstable measurement stops (and says so)
    seed: int = 0


#: A timing is stable when its best STABLE_BEST repeats lie within a relative STABLE_SPREAD.
STABLE_BEST = 3
STABLE_SPREAD = 0.05


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stable(times) -> bool:
    """Whether the best :data:`STABLE_BEST` of ``times`` lie within :data:`STABLE_SPREAD` of the best."""
    if len(times) < STABLE_BEST:
        return False
    best = sorted(times)[:STABLE_BEST]
    return best[-1] - best[0] <= STABLE_SPREAD * best[0]


def _time(fn, device, min_time, max_repeats, max_time=None):
    """(milliseconds, stable) of ``fn``: the minimum over repeats after a warm-up call. Repeats
    until stable (:func:`_stable`) and ``min_time`` seconds or ``max_repeats`` calls are done,
    or, unstable, until ``max_time`` seconds (default ``10 * min_time``) have passed."""
    max_time = 10 * min_time if max_time is None else max_time
    fn()  # warm-up (and first-use compilation)
    _sync(device)
    times = []
    start = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - start
        if len(times) >= 3 and (elapsed >= min_time or len(times) >= max_repeats) and _stable(times):
            break
        if elapsed >= max_time:
            break
    # the minimum: on a shared, noisy machine it is the best estimate of the cost itself
    return min(times) * 1e3, _stable(times)


def _cases(op, inp, ws, ref, a):
    """(warp_fwd, ref_fwd, leaves_warp, leaves_ref, bytes) closures for one op."""
    grid = inp.grid
    base, fused = op.split("_")[0], op.endswith("_fused")
    if base == "transform":
        def make(impl):
            phi = inp.phi1.detach().clone().requires_grad_(True)
            q = inp.q1.detach().clone().requires_grad_(True)
            return (lambda: impl.transform(phi, grid, q) if impl is ws else impl.transform_ref(phi, grid, q)), [phi, q]

        fw, lw = make(ws)
        fr, lr = make(ref)
        B = inp.q1.shape[0]
        nbytes = (inp.phi1.numel() + B * grid.node_count) * inp.phi1.element_size()
        return fw, fr, lw, lr, nbytes

    wfun = getattr(ws, base)
    rfun = getattr(ref, f"{base}_ref")
    kw = {} if base == "contact" else {"sharpness": a}
    if fused:
        def make(fun):
            q1 = inp.q1.detach().clone().requires_grad_(True)
            q2 = inp.q2.detach().clone().requires_grad_(True)
            return (lambda: fun(inp.phi1, inp.phi2, grid, q1=q1, q2=q2, **kw)), [q1, q2]

        nbytes = (inp.phi1.numel() + inp.phi2.numel()) * inp.phi1.element_size()
    else:
        with torch.no_grad():
            dense1 = ws.transform(inp.phi1, grid, inp.q1)
            dense2 = ws.transform(inp.phi2, grid, inp.q2)

        def make(fun):
            p1 = dense1.detach().clone().requires_grad_(True)
            p2 = dense2.detach().clone().requires_grad_(True)
            return (lambda: fun(p1, p2, grid, **kw)), [p1, p2]

        nbytes = (dense1.numel() + dense2.numel()) * dense1.element_size()
    fw, lw = make(wfun)
    fr, lr = make(rfun)
    return fw, fr, lw, lr, nbytes


def events_ms(fn, repeats=20):
    """GPU time of one ``fn()`` [ms]: CUDA events around ``repeats`` back-to-back calls, after
    one warm-up call (the device work alone, as long as the host keeps ahead of it)."""
    fn()
    torch.cuda.synchronize()
    start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(repeats):
        fn()
    stop.record()
    stop.synchronize()
    return start.elapsed_time(stop) / repeats


def transform_kernel_ms(inp, device, repeats=20):
    """(GPU time of the dense transform's launch alone [ms], stable) (the kernel ``transform``
    runs; no Python, no validation, no quad building): CUDA events around back-to-back
    launches (taken as stable); on the CPU the launch's wall time (:func:`_time`)."""
    from warp_sdf._bench_api import transform_case

    case = transform_case(inp.phi1, inp.grid, inp.q1)  # as transform() prepares it, quads built once
    out = case.new_out()

    def once():
        case.launch(out)

    if device.type == "cuda":
        return events_ms(once, repeats), True
    return _time(once, device, 0.2, repeats)


def _fwd_bwd(fwd, leaves):
    def step():
        for t in leaves:
            t.grad = None
        out = fwd()
        out.sum().backward()

    return step


def _case_list(cfg: BenchKernelsConfig):
    """(dim, shape, batch, op) of every case, in run order."""
    out = []
    for dim in cfg.dims:
        shape, batches = SIZES[dim]
        for B in tuple(cfg.batches.get(dim, batches)):
            out += [(dim, shape, B, op) for op in cfg.ops]
    return out


def run_benchmark(cfg: BenchKernelsConfig, progress=print, bar=None) -> list[dict]:
    """Every case of ``cfg``: one result dict per case, passed to ``progress`` as a formatted
    table row when done; ``bar`` (a tqdm bar, optional) advances one step per case."""
    import warp_sdf as ws
    from warp_sdf import reference as ref

    device = torch.device(cfg.device)
    torch.set_num_threads(cfg.threads)
    rows = []
    inp = key = None
    for dim, shape, B, op in _case_list(cfg):
        if bar is not None:
            bar.set_postfix_str(f"{op} {dim} batch {B}", refresh=True)
        if key != (dim, B):
            key = (dim, B)
            inp = ref.make_inputs(shape, batch=(B,), phi_batch=(), seed=cfg.seed, dtype=torch.float32, device=device)
        a = 4.0 / min(inp.grid.spacing)
        fw, fr, lw, lr, nbytes = _cases(op, inp, ws, ref, a)
        row = {"op": op, "dim": dim, "shape": list(shape), "batch": B, "bytes": nbytes}
        unstable = []  # the names of the measurements that never settled
        with torch.no_grad():
            for name, fn in (("warp_fwd_ms", fw), ("ref_fwd_ms", fr)):
                row[name], stable = _time(fn, device, cfg.min_time, cfg.max_repeats, cfg.max_time)
                unstable += [] if stable else [name]
        for name, fn in (("warp_fwdbwd_ms", _fwd_bwd(fw, lw)), ("ref_fwdbwd_ms", _fwd_bwd(fr, lr))):
            row[name], stable = _time(fn, device, cfg.min_time, cfg.max_repeats, cfg.max_time)
            unstable += [] if stable else [name]
        row["speedup_fwd"] = row["ref_fwd_ms"] / row["warp_fwd_ms"]
        row["speedup_fwdbwd"] = row["ref_fwdbwd_ms"] / row["warp_fwdbwd_ms"]
        row["warp_fwd_gbps"] = nbytes / (row["warp_fwd_ms"] * 1e-3) / 1e9
        if op == "transform":
            row["kernel_ms"], stable = transform_kernel_ms(inp, device)
            unstable += [] if stable else ["kernel_ms"]
            row["kernel_gbps"] = nbytes / (row["kernel_ms"] * 1e-3) / 1e9
        if op.endswith("_fused"):
            with torch.no_grad():
                v_fused = fw().double()
                base = op.split("_")[0]
                kw = {} if base == "contact" else {"sharpness": a}
                v_full = getattr(ws, base)(
                    ws.transform(inp.phi1, inp.grid, inp.q1), ws.transform(inp.phi2, inp.grid, inp.q2),
                    inp.grid, **kw,
                ).double()
                v_ref = fr().double()
            scale = v_full.abs().max().clamp(min=1e-30)
            row["fused_vs_full_rel"] = float(((v_fused - v_full).abs().max() / scale))
            row["warp_vs_ref_rel"] = float(((v_fused - v_ref).abs().max() / v_ref.abs().max().clamp(min=1e-30)))
        row["stable"] = not unstable
        if unstable:
            row["unstable"] = unstable
        rows.append(row)
        progress(_format_row(row))
        if bar is not None:
            bar.update(1)
    return rows


UNSTABLE_NOTE = "unstable (machine busy)"
HEADER = (
    f"{'op':<16}{'size':>12}{'batch':>6} | {'Warp fwd':>10}{'ref fwd':>10}{'speedup':>8} | "
    f"{'Warp f+b':>10}{'ref f+b':>10}{'speedup':>8} | {'Warp fwd':>9} | {'fused-full':>10} | note\n"
    f"{'':<16}{'[nodes]':>12}{'':>6} | {'[ms]':>10}{'[ms]':>10}{'[x]':>8} | "
    f"{'[ms]':>10}{'[ms]':>10}{'[x]':>8} | {'[GB/s]':>9} | {'[rel]':>10} |"
)
LEGEND = f"""\
Warp fwd, ref fwd: one forward call of the Warp op and of the plain-torch reference
  (warp_sdf.reference), synced wall time, the minimum over repeats [ms].
Warp f+b, ref f+b: forward + backward [ms] (transform: gradients to phi and q; unfused
  functionals: to both dense SDFs; *_fused: to both poses).
speedup: ref time / Warp time.
Warp fwd [GB/s]: the bytes the op must move (SDFs read, dense output written) / Warp fwd time.
fused-full: |fused (culled) value - full-grid value| / max |full-grid value|, *_fused only.
{UNSTABLE_NOTE}: a timing whose best {STABLE_BEST} repeats stayed more than \
{100 * STABLE_SPREAD:.0f} % apart for its whole time cap."""


def _format_row(r):
    size = "x".join(map(str, r["shape"]))
    rel = f"{r['fused_vs_full_rel']:.1e}" if "fused_vs_full_rel" in r else ""
    note = "" if r.get("stable", True) else UNSTABLE_NOTE
    return (
        f"{r['op']:<16}{size:>12}{r['batch']:>6} | {r['warp_fwd_ms']:>10.3f}{r['ref_fwd_ms']:>10.3f}"
        f"{r['speedup_fwd']:>8.1f} | {r['warp_fwdbwd_ms']:>10.3f}{r['ref_fwdbwd_ms']:>10.3f}"
        f"{r['speedup_fwdbwd']:>8.1f} | {r['warp_fwd_gbps']:>9.2f} | {rel:>10} | {note}"
    ).rstrip()


# The performance targets (fused f+b speed-up over the reference; dense transform share
# of device-copy bandwidth), per device type: (op, dim, batch, threshold)
TARGETS = {
    "cpu": [("collision_fused", "2d", 64, 5.0), ("goal_fused", "2d", 64, 5.0),
            ("collision_fused", "3d", 8, 5.0), ("goal_fused", "3d", 8, 5.0)],
    "cuda": [(op, dim, b, 10.0) for dim, b in (("2d", 1024), ("3d", 64))
             for op in ("collision_fused", "goal_fused", "contact_fused")],
}
BANDWIDTH_TARGET = {"cuda": ("transform", "3d", 64, 0.25)}


def check_targets(rows: list[dict], device_type: str) -> list[dict]:
    """The targets measured in ``rows`` (absent cases are skipped): one dict per target with
    ``what``, ``value``, ``threshold`` and ``met``."""
    by = {(r["op"], r["dim"], r["batch"]): r for r in rows}
    out = []
    for op, dim, b, x in TARGETS.get(device_type, []):
        r = by.get((op, dim, b))
        if r is not None:
            out.append({"what": f"{op} {dim} batch {b} f+b speed-up", "value": r["speedup_fwdbwd"], "threshold": x,
                        "met": r["speedup_fwdbwd"] >= x})
            if device_type == "cpu" and "fused_vs_full_rel" in r:  # ... while equal to the full grid
                out.append({"what": f"{op} {dim} batch {b} fused vs full (rel), at most", "value": r["fused_vs_full_rel"],
                            "threshold": 1e-5, "met": r["fused_vs_full_rel"] <= 1e-5})
    if device_type in BANDWIDTH_TARGET:
        op, dim, b, frac = BANDWIDTH_TARGET[device_type]
        r = by.get((op, dim, b))
        if r is not None and "fraction_of_copy_bw" in r:
            out.append({"what": f"{op} {dim} batch {b} forward, share of device copy", "value": r["fraction_of_copy_bw"],
                        "threshold": frac, "met": r["fraction_of_copy_bw"] >= frac})
            if "kernel_fraction_of_copy_bw" in r:
                out.append({"what": f"{op} {dim} batch {b} kernel alone, share of device copy",
                            "value": r["kernel_fraction_of_copy_bw"], "threshold": frac,
                            "met": r["kernel_fraction_of_copy_bw"] >= frac})
    return out


def copy_bandwidth_gbps(device, nbytes=1 << 30):
    """Device-to-device copy rate [GB/s], counting bytes read and written (the bandwidth reference)."""
    src = torch.empty(nbytes // 4, dtype=torch.float32, device=device)
    dst = torch.empty_like(src)
    ms, _ = _time(lambda: dst.copy_(src), device, 0.3, 20)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def to_markdown(rows: list[dict]) -> str:
    """The results as a markdown table (what docs/benchmarks.md shows)."""
    head = ("| op | size | batch | Warp fwd [ms] | ref fwd [ms] | speedup | Warp f+b [ms] | ref f+b [ms] | speedup | "
            "Warp fwd [GB/s] | fused vs full (rel) | note |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n")
    lines = []
    for r in rows:
        rel = f"{r['fused_vs_full_rel']:.1e}" if "fused_vs_full_rel" in r else ""
        note = "" if r.get("stable", True) else UNSTABLE_NOTE
        lines.append(
            f"| {r['op']} | {'x'.join(map(str, r['shape']))} | {r['batch']} | {r['warp_fwd_ms']:.3f} | "
            f"{r['ref_fwd_ms']:.3f} | {r['speedup_fwd']:.1f} | {r['warp_fwdbwd_ms']:.3f} | {r['ref_fwdbwd_ms']:.3f} | "
            f"{r['speedup_fwdbwd']:.1f} | {r['warp_fwd_gbps']:.2f} | {rel} | {note} |"
        )
    return head + "\n".join(lines) + "\n"


def _machine(device):
    info = {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version()}
    info["torch"] = torch.__version__
    try:
        import warp

        info["warp"] = warp.__version__
    except ImportError:  # pragma: no cover
        pass
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["copy_gbps"] = copy_bandwidth_gbps(device)
    else:
        info["copy_gbps"] = copy_bandwidth_gbps(device, 1 << 28)
    try:
        info["commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except Exception:
        # no git checkout (e.g. a copied working tree on a GPU machine): say which source it is
        info["commit"] = os.environ.get("WARP_SDF_COMMIT", "unknown")
    info["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return info


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--markdown", default=None, help="also write the table as markdown here")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the reference")
    parser.add_argument("--ops", default=",".join(OPS), help="comma-separated subset of: " + ",".join(OPS))
    parser.add_argument("--dims", default="2d,3d", help="2d, 3d or both")
    parser.add_argument("--batches-2d", default=None, help="override, e.g. 1,64")
    parser.add_argument("--batches-3d", default=None, help="override, e.g. 1,8")
    parser.add_argument("--min-time", type=float, default=0.3,
                        help="seconds of repeats per measurement once its timing is stable")
    parser.add_argument("--max-time", type=float, default=None,
                        help="seconds after which a measurement that is not stable stops and is marked "
                             "unstable (default 10 x --min-time)")


def run(args) -> int:
    batches = {}
    if args.batches_2d:
        batches["2d"] = [int(b) for b in args.batches_2d.split(",")]
    if args.batches_3d:
        batches["3d"] = [int(b) for b in args.batches_3d.split(",")]
    ops = tuple(o for o in args.ops.split(",") if o)
    bad = [o for o in ops if o not in OPS]
    if bad:
        raise SystemExit(f"--ops: unknown op(s) {bad}; choose from {list(OPS)}")
    cfg = BenchKernelsConfig(
        device=args.device, threads=args.threads, ops=ops, dims=tuple(args.dims.split(",")),
        batches=batches, min_time=args.min_time,
        max_time=10 * args.min_time if args.max_time is None else args.max_time,
    )
    device = torch.device(cfg.device)
    from tqdm import tqdm

    from warp_sdf import _warp

    _warp.wp()  # initialised (quietly) before the table starts
    rule = "-" * len(HEADER.splitlines()[0])
    print(HEADER)
    print(rule, flush=True)
    with tqdm(total=len(_case_list(cfg)), desc="bench kernels", unit="case", file=sys.stderr,
              dynamic_ncols=True) as bar:
        rows = run_benchmark(cfg, progress=lambda line: bar.write(line, file=sys.stdout), bar=bar)
    print(rule)
    print(LEGEND)
    unstable = [r for r in rows if not r["stable"]]
    if unstable:
        print(f"{len(unstable)} of {len(rows)} cases {UNSTABLE_NOTE}: their times are upper bounds; "
              "rerun on a quieter machine")
    machine = _machine(device)
    for r in rows:
        r["fraction_of_copy_bw"] = r["warp_fwd_gbps"] / machine["copy_gbps"]
        if "kernel_gbps" in r:
            r["kernel_fraction_of_copy_bw"] = r["kernel_gbps"] / machine["copy_gbps"]
    print(f"device copy: {machine['copy_gbps']:.0f} GB/s (read + write)")
    for r in rows:
        if "kernel_ms" in r:
            print(
                f"transform kernel alone {'x'.join(map(str, r['shape']))} batch {r['batch']}: {r['kernel_ms']:.3f} ms, "
                f"{r['kernel_gbps']:.0f} GB/s = {100 * r['kernel_fraction_of_copy_bw']:.1f}% of device copy"
            )
    targets = check_targets(rows, device.type)
    if targets:
        print("targets:")
        for t in targets:
            rel = "<=" if t["what"].endswith("at most") else ">="
            print(f"  {t['what']}: {t['value']:.3g} (target {rel} {t['threshold']:g}) {'met' if t['met'] else 'NOT met'}")
    out = {"config": asdict(cfg), "machine": machine, "results": rows, "targets": targets}
    from warp_sdf.sim.storage import json_safe

    with open(args.json, "w") as f:  # strict JSON: a missing figure (NaN) is written as null
        json.dump(json_safe(out), f, indent=2, allow_nan=False)
    print(f"wrote {args.json}")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(to_markdown(rows))
        print(f"wrote {args.markdown}")
    return 0
