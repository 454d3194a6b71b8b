"""The kernel modules compile for CUDA on any machine: Warp's NVRTC builds the PTX without a GPU,
so a CUDA-only compile error (in a ``func_native`` snippet, say) shows in CI too.

The checks of what the compiler made of the quad transform kernel (its PTX loads, its
register count) are opt-in, marker ``ptx``: they hold for this Warp and CUDA compiler, and
an upgrade may change the counts without a bug. Run them with ``--run-ptx`` (or
``WARP_SDF_RUN_PTX=1``); ``scripts/gpu_run.sh tests`` does.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest


def _warp_with_nvrtc():
    from warp_sdf import _warp

    wp = _warp.wp()
    if not wp.get_cuda_toolkit_version():
        pytest.skip("this Warp build has no CUDA compiler (NVRTC)")
    return wp


def _modules():
    """Every kernel module: one per file of kernels/, and the quad kernel's own (launched at
    another block size, ``module="unique"``)."""
    import warp_sdf.kernels as K
    from warp_sdf.kernels import mesh, pairs, sampling, transform

    return [sampling, transform, pairs, mesh, K.transform_quads_kernel.module]


def _ptx_entries(wp, tmp_path, modules):
    ptx = ""
    for module in modules:
        (path,) = wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path), use_ptx=True)
        ptx += Path(path).read_text(errors="replace")
    return {m.group(1): m.group(0) for m in re.finditer(r"\.visible \.entry (\w+)\((?:.|\n)*?\n\}", ptx)}


def test_kernels_compile_for_sm90(tmp_path):
    wp = _warp_with_nvrtc()
    bodies = _ptx_entries(wp, tmp_path, _modules())
    names = {re.sub(r"_[0-9a-f]{8}_cuda_kernel_forward$", "", n) for n in bodies}
    import warp_sdf.kernels as K

    expected = {k.key for k in K.GENERIC_KERNELS} | {"transform_quads_kernel", "make_quads_kernel", "mesh_sdf_kernel"}
    assert expected <= names, expected - names


@pytest.mark.ptx
def test_quad_transform_kernel_ptx_loads(tmp_path):
    # load_quad's float4 read: 16-byte loads of the quads (the compiler unrolls the run loops,
    # so there are several copies), and no scalar load in the loops: the only 4-byte loads
    # are the per-thread pose (12), geometry (18) and row index (1); quads read as scalars
    # would add four per copy
    wp = _warp_with_nvrtc()
    import warp_sdf.kernels as K

    bodies = _ptx_entries(wp, tmp_path, [K.transform_quads_kernel.module])
    quads = [b for n, b in bodies.items() if n.startswith("transform_quads_kernel")]
    assert quads and quads[0].count("ld.global.nc.v4.f32") >= 3
    assert len(re.findall(r"\bld\.global\.(?:nc\.)?[fs]32\b", quads[0])) <= 31
    # the cell lookup's floor without conversions (kernels.transform.floor_i32 / floor_f32)
    assert "add.rm.f32" in quads[0]


@pytest.mark.ptx
def test_quad_transform_kernel_keeps_its_occupancy(tmp_path):
    # ptxas's register count of the quad kernel, from the cubin: at most 48 keeps 10 blocks of
    # 128 threads per SM (64: 8); an innocent-looking change once took it to 96 (5 blocks,
    # 15 % slower), and the grid-stride loop Warp emits by default costs 16
    wp = _warp_with_nvrtc()
    import warp_sdf.kernels as K
    from warp_sdf.cubin import register_counts

    (path,) = wp.compile_aot_module(K.transform_quads_kernel.module, arch=90, module_dir=str(tmp_path), use_ptx=False)
    regs = {n: r for n, r in register_counts(Path(path).read_bytes()).items() if n.startswith("transform_quads_kernel")}
    assert regs and max(regs.values()) <= 48, regs
