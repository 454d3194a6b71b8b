"""A second checkout (or git worktree) runs its own code, whichever checkout was installed."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_second_checkout_imports_its_own_subpackages(tmp_path):
    """An editable install maps warp_sdf.kernels / .sim / .training to the checkout it was made
    from; a second checkout running ``python -m`` from its root must get its own directories."""
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(ROOT / "pyproject.toml", other)
    skip = shutil.ignore_patterns("__pycache__", "checkpoints", "*.pt")
    for d in ("warp_sdf", "kernels", "sim", "training"):
        shutil.copytree(ROOT / d, other / d, ignore=skip)
    code = ("import warp_sdf, warp_sdf.kernels, warp_sdf.sim, warp_sdf.training, warp_sdf.training.train as t; "
            "print(warp_sdf.__file__, warp_sdf.kernels.__file__, warp_sdf.sim.__file__, "
            "warp_sdf.training.__file__, t.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=other, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    files = out.stdout.split()
    assert len(files) == 5 and all(Path(f).resolve().is_relative_to(other.resolve()) for f in files), files
    # and this checkout still imports its own
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert all(Path(f).resolve().is_relative_to(ROOT) for f in out.stdout.split()), out.stdout
