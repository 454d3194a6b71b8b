"""Compile the kernel module for a CUDA architecture through NVRTC (no GPU needed) and report,
per kernel entry, its PTX lines, global loads / stores, 16-byte loads and registers per thread
(from the cubin's EIATTR_REGCOUNT; ptxas's count, which sets the occupancy): an offline check
of what a kernel change does to the CUDA code.

Usage: python3 scripts/ptx_stats.py [ARCH=90] [NAME_FILTER=transform] [OUT_DIR=/tmp/warp_sdf_ptx] [SDF_OPS_PY]

SDF_OPS_PY: compile that file instead of the installed ``warp_sdf.kernels.sdf_ops`` (for
comparing another commit's kernels: ``git show <sha>:kernels/sdf_ops.py > /tmp/x.py``).
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path


def entries(ptx: str):
    for part in re.split(r"\n(?=\.visible \.entry )", ptx):
        m = re.match(r"\.visible \.entry (\w+)\(", part)
        if m:
            yield m.group(1), part


def main(arch=90, name_filter="transform", out_dir="/tmp/warp_sdf_ptx", source=None):
    import warp as wp

    wp.config.quiet = True
    wp.init()
    if not wp.get_cuda_toolkit_version():
        sys.exit("this Warp build has no CUDA compiler (NVRTC)")
    if source:
        spec = importlib.util.spec_from_file_location(f"sdf_ops_{Path(source).stem}", source)
        K = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = K
        spec.loader.exec_module(K)
    else:
        import warp_sdf.kernels.sdf_ops as K

    from warp_sdf.cubin import register_counts

    # the module, and the modules of kernels declared with module="unique" (the quad kernel)
    modules = [K] + [k.module for k in vars(K).values() if isinstance(k, wp.Kernel) and k.module.name != K.__name__]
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
