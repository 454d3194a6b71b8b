"""Packaging contract: one import name, light import, the CLI routes."""

import subprocess
import sys


def test_import_is_light():
    """import warp_sdf loads neither newton, rerun nor Warp (Warp loads on the first launch)."""
    code = (
        "import sys, warp_sdf, warp_sdf.sim; "
        "heavy = [m for m in ('newton', 'rerun', 'warp', 'ray') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"heavy modules imported: {out.stdout.strip()}"


def test_subpackages_map_to_folders():
    import warp_sdf.kernels.sdf_ops as k
    import warp_sdf.sim as s

    assert k.__file__.replace("\\", "/").endswith("kernels/sdf_ops.py")
    assert s.__file__.replace("\\", "/").endswith("sim/__init__.py")


def test_cli_bench_kernels_help():
    out = subprocess.run(
        [sys.executable, "-m", "warp_sdf.cli", "bench", "kernels", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--json" in out.stdout
