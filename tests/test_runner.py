"""The evaluations' scene runner (warp_sdf.planning._runner): rows in order of finishing, resumable, the same
rows from worker processes as in-process."""

import json
import os

import pytest

from warp_sdf.planning import _runner


def _square(job):
    settings, index = job
    return {"index": index, "value": index * index + settings["offset"], "pid": os.getpid()}


@pytest.mark.parametrize("workers", [1, 2])
def test_run_scenes_writes_a_row_per_scene_and_resumes(tmp_path, workers):
    rows = tmp_path / "rows.jsonl"
    settings = {"offset": 3}
    done = _runner.run_scenes(settings, range(3), rows, _square, None, workers=workers, progress=False)
    assert {i: r["value"] for i, r in done.items()} == {0: 3, 1: 4, 2: 7}
    assert len(rows.read_text().splitlines()) == 3
    # a rerun over more scenes solves only the new ones
    done = _runner.run_scenes(settings, range(5), rows, _square, None, workers=workers, progress=False)
    lines = [json.loads(l) for l in rows.read_text().splitlines()]
    assert sorted(r["index"] for r in lines) == [0, 1, 2, 3, 4] and done[4]["value"] == 19
    if workers > 1:
        assert all(r["pid"] != os.getpid() for r in lines)


def test_every_scene_gives_the_device_memory_back(tmp_path, monkeypatch):
    """run_scenes releases the device memory after each scene, also after one that raised."""
    calls = []
    monkeypatch.setattr(_runner, "release_device_memory", lambda: calls.append(1))
    _runner.run_scenes({"offset": 0}, range(3), tmp_path / "rows.jsonl", _square, None, workers=1, progress=False)
    assert len(calls) == 3

    def boom(job):
        raise ValueError("scene failed")

    with pytest.raises(ValueError):
        _runner.solve_then_release(boom, ({}, 0))
    assert len(calls) == 4


def test_release_device_memory_is_safe_without_cuda():
    _runner.release_device_memory()  # CUDA never initialised here: nothing to give back, no error
