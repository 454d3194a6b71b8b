"""The kernel module compiles for CUDA on any machine: Warp's NVRTC builds the PTX without a GPU,
so a CUDA-only compile error (in a ``func_native`` snippet, say) shows in CI too."""

from __future__ import annotations

import re
from pathlib import Path

import pytest


def test_kernels_compile_for_sm90(tmp_path):
    import warp as wp

    wp.init()
    if not wp.get_cuda_toolkit_version():
        pytest.skip("this Warp build has no CUDA compiler (NVRTC)")
    import warp_sdf.kernels.sdf_ops as K

    # the module, and the quad kernel's own module (kernels.sdf_ops: launched at another block size)
    ptx = ""
    for module in (K, K.transform_quads_kernel.module):
        (path,) = wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path), use_ptx=True)
        ptx += Path(path).read_text(errors="replace")
    bodies = {m.group(1): m.group(0) for m in re.finditer(r"\.visible \.entry (\w+)\((?:.|\n)*?\n\}", ptx)}
    names = {re.sub(r"_[0-9a-f]{8}_cuda_kernel_forward$", "", n) for n in bodies}
    assert {"transform_sdf_kernel", "transform_quads_kernel", "integrate_pair_kernel", "min_node_kernel"} <= names
    quads = [b for n, b in bodies.items() if n.startswith("transform_quads_kernel")]
    # load_quad's float4 read: 16-byte loads of the quads (the compiler unrolls the run loops,
    # so there are several copies), and no scalar load in the loops: the only 4-byte loads
    # are the per-thread pose (12), geometry (18) and row index (1); quads read as scalars
    # would add four per copy
    assert quads and quads[0].count("ld.global.nc.v4.f32") >= 3
    assert len(re.findall(r"\bld\.global\.(?:nc\.)?[fs]32\b", quads[0])) <= 31
    # the cell lookup's floor without conversions (kernels.sdf_ops.floor_i32 / floor_f32)
    assert "add.rm.f32" in quads[0]


def test_quad_transform_kernel_keeps_its_occupancy(tmp_path):
    # ptxas's register count of the quad kernel, from the cubin: at most 48 keeps 10 blocks of
    # 128 threads per SM (64: 8); an innocent-looking change once took it to 96 (5 blocks,
    # 15 % slower), and the grid-stride loop Warp emits by default costs 16
    import warp as wp

    from warp_sdf.cubin import register_counts

    wp.init()
    if not wp.get_cuda_toolkit_version():
        pytest.skip("this Warp build has no CUDA compiler (NVRTC)")
    import warp_sdf.kernels.sdf_ops as K

    (path,) = wp.compile_aot_module(K.transform_quads_kernel.module, arch=90, module_dir=str(tmp_path), use_ptx=False)
    regs = {n: r for n, r in register_counts(Path(path).read_bytes()).items() if n.startswith("transform_quads_kernel")}
    assert regs and max(regs.values()) <= 48, regs
