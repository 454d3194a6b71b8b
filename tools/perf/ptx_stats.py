"""Compile the kernel modules for a CUDA architecture through NVRTC (no GPU needed) and report,
per kernel entry, its PTX lines, global loads / stores, 16-byte loads and registers per thread
(from the cubin's EIATTR_REGCOUNT; ptxas's count, which sets the occupancy): an offline check
of what a kernel change does to the CUDA code.

Usage: python3 tools/perf/ptx_stats.py [ARCH=90] [NAME_FILTER=transform] [OUT_DIR=/tmp/warp_sdf_ptx]

To compare another commit's kernels, run it with that commit's tree on ``PYTHONPATH`` (e.g.
``git worktree add /tmp/old <sha>``, then ``PYTHONPATH=/tmp/old/...`` of an install of it).
The opt-in test ``pytest --run-ptx tests/test_cuda_compile.py`` holds the quad kernel to
the counts this reports.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path


def entries(ptx: str):
    for part in re.split(r"\n(?=\.visible \.entry )", ptx):
        m = re.match(r"\.visible \.entry (\w+)\(", part)
        if m:
            yield m.group(1), part


def main(arch=90, name_filter="transform", out_dir="/tmp/warp_sdf_ptx"):
    from warp_sdf import _warp

    wp = _warp.wp()
    if not wp.get_cuda_toolkit_version():
        sys.exit("this Warp build has no CUDA compiler (NVRTC)")
    import warp_sdf.kernels as K
    from warp_sdf.cubin import register_counts
    from warp_sdf.kernels import mesh, pairs, sampling, transform

    # one Warp module per file of kernels/, and the modules of kernels declared with
    # module="unique" (the quad kernel)
    modules = [sampling, transform, pairs, mesh]
    modules += [k.module for m in modules for k in vars(m).values()
                if isinstance(k, wp.Kernel) and k.module.name != m.__name__]
    modules = list({id(m): m for m in modules}.values())
    assert any(getattr(m, "name", "").startswith("transform_quads") for m in modules), K.transform_quads_kernel
    ptx, regs = "", {}
    for module in modules:
        (path,) = wp.compile_aot_module(module, arch=int(arch), module_dir=out_dir, use_ptx=True)
        (cubin,) = wp.compile_aot_module(module, arch=int(arch), module_dir=out_dir + "_cubin", use_ptx=False)
        regs.update(register_counts(Path(cubin).read_bytes()))
        ptx += Path(path).read_text(errors="replace")
    print(f"{'kernel':70s} {'lines':>6s} {'ld.global':>9s} {'v4 loads':>8s} {'st.global':>9s} {'regs':>5s}")
    for name, body in entries(ptx):
        if name_filter in name:
            loads = len(re.findall(r"\bld\.global\.", body))
            stores = len(re.findall(r"\bst\.global\.", body))
            v4 = body.count("ld.global.nc.v4.f32")
            print(f"{name:70s} {body.count(chr(10)):6d} {loads:9d} {v4:8d} {stores:9d} {regs.get(name, -1):5d}")
    return ptx


if __name__ == "__main__":
    main(*sys.argv[1:])
