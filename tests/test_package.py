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
    import warp_sdf.kernels.transform as k
    import warp_sdf.sim as s

    assert k.__file__.replace("\\", "/").endswith("kernels/transform.py")
    assert s.__file__.replace("\\", "/").endswith("sim/__init__.py")


def test_cli_bench_kernels_help():
    out = subprocess.run(
        [sys.executable, "-m", "warp_sdf.cli", "bench", "kernels", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--json" in out.stdout


def test_cli_bench_kernels_runs_and_reports_targets(tmp_path):
    # one real target case at a tiny time budget: the table, the JSON and the target check
    import json

    out = tmp_path / "bench.json"
    res = subprocess.run(
        [sys.executable, "-m", "warp_sdf.cli", "bench", "kernels", "--ops", "collision_fused", "--dims", "2d",
         "--batches-2d", "64", "--min-time", "0.01", "--threads", "1", "--json", str(out)],
        capture_output=True, text=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "collision_fused" in res.stdout and "targets:" in res.stdout
    # units in the header, a legend under the table, no Warp module-load lines in it, progress on stderr
    assert "[ms]" in res.stdout and "speedup: ref time / Warp time" in res.stdout
    assert "Module " not in res.stdout and "bench kernels" in res.stderr
    data = json.loads(out.read_text())
    (row,) = data["results"]
    assert isinstance(row["stable"], bool) and (row["stable"] or row["unstable"])
    assert row["op"] == "collision_fused" and row["batch"] == 64 and row["fused_vs_full_rel"] <= 1e-5
    whats = {t["what"]: t for t in data["targets"]}
    speed = whats["collision_fused 2d batch 64 f+b speed-up"]
    assert speed["threshold"] == 5.0 and speed["met"] == (row["speedup_fwdbwd"] >= 5.0)
    assert whats["collision_fused 2d batch 64 fused vs full (rel), at most"]["met"]


def test_bench_timing_repeats_until_stable_or_says_not():
    import time

    from warp_sdf import bench_kernels as bk

    assert bk._stable([1.0, 1.04, 1.02, 3.0]) and not bk._stable([1.0, 1.06, 1.2]) and not bk._stable([1.0, 1.0])
    cpu = __import__("torch").device("cpu")
    # each call twice as long as the one before: the best three never come within 5 %
    delays = iter([0.001 * 2 ** i for i in range(20)])
    ms, stable = bk._time(lambda: time.sleep(next(delays)), cpu, min_time=0.0, max_repeats=3, max_time=0.05)
    assert not stable and ms >= 2.0  # the first timed call slept 2 ms (after a 1 ms warm-up)
    ms, stable = bk._time(lambda: None, cpu, min_time=0.0, max_repeats=3, max_time=5.0)
    assert stable
