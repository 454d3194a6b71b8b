"""The evaluations' scene runner (warp_sdf.planning._runner): rows in order of finishing, resumable, the same
rows from worker processes as in-process."""

import json
import os

import pytest

from warp_sdf.planning import _runner


def _square(job):
    settings, index = job
    return {"index": index, "value": index * index + settings["offset"], "pid": os.getpid()}


def _oom_on_one(job):
    if job[1] == 1:
        return {"index": 1, "error": "OutOfMemoryError: CUDA out of memory.", "coverage": 0.0}
    return _square(job)


def _device_lost_on_one(job):
    """Scene 1 meets a sticky CUDA error the first time it runs (a marker file says it did), every scene its process
    runs after it would fail; the others are squares, each taking a moment (so both workers draw scenes)."""
    import time

    settings, index = job
    time.sleep(0.3)
    marker = settings["marker"]
    if index == 1 and not os.path.exists(marker):
        open(marker, "w").close()
        return {"index": 1, "coverage": 0.0, "error": "AcceleratorError: CUDA error: an illegal memory access was "
                                                      "encountered\nSearch for `cudaErrorIllegalAddress' ..."}
    return _square(job)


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


def test_a_scene_that_ran_out_of_memory_runs_again(monkeypatch):
    """An out-of-memory row is solved again after the memory is given back (up to RESOURCE_RETRIES times); a scene
    that keeps failing keeps its last row, marked with the retries, and a plain failure is not retried."""
    monkeypatch.setattr(_runner, "RESOURCE_BACKOFF_S", 0.0)
    attempts = []

    def flaky(job):
        attempts.append(job[1])
        if len(attempts) < 2:
            return {"index": job[1], "error": "OutOfMemoryError: CUDA out of memory.", "coverage": 0.0}
        return {"index": job[1], "coverage": 1.0}

    row = _runner.solve_then_release(flaky, ({}, 7))
    assert row["coverage"] == 1.0 and row["resource_retries"] == 1 and attempts == [7, 7]

    def oom(job):
        attempts.append(job[1])
        return {"index": job[1], "error": "OutOfMemoryError: no", "coverage": 0.0}

    attempts.clear()
    row = _runner.solve_then_release(oom, ({}, 3))
    assert len(attempts) == _runner.RESOURCE_RETRIES + 1 and _runner.resource_failure(row)
    assert row["resource_retries"] == _runner.RESOURCE_RETRIES

    def bad_scene(job):
        attempts.append(job[1])
        return {"index": job[1], "error": "ValueError: off the table", "coverage": 0.0}

    attempts.clear()
    assert "resource_retries" not in _runner.solve_then_release(bad_scene, ({}, 1)) and attempts == [1]


def test_a_scene_out_of_memory_is_not_a_result(tmp_path, monkeypatch, capsys):
    """A scene whose row (after its retries) is still an out-of-memory failure is written, left out of the returned
    rows (a summary would count it as 0 % coverage) and named on stderr; the next run solves it."""
    monkeypatch.setattr(_runner, "RESOURCE_BACKOFF_S", 0.0)
    rows = tmp_path / "rows.jsonl"
    done = _runner.run_scenes({"offset": 0}, range(3), rows, _oom_on_one, None, workers=1, progress=False)
    assert sorted(done) == [0, 2] and len(rows.read_text().splitlines()) == 3
    assert "1 scene(s) failed for want of the machine" in capsys.readouterr().err
    done = _runner.run_scenes({"offset": 0}, range(3), rows, _square, None, workers=1, progress=False)
    assert sorted(done) == [0, 1, 2] and done[1]["value"] == 1


def test_release_device_memory_is_safe_without_cuda():
    _runner.release_device_memory()  # CUDA never initialised here: nothing to give back, no error


def test_a_worker_whose_cuda_context_is_lost_runs_no_more_scenes(monkeypatch):
    """After a row with a sticky CUDA error (an illegal memory access: every later launch of the process fails), the
    worker does not run the scenes it draws: it gives DeviceLost rows for them, which are not results; the error's
    own row is not retried in the same process either."""
    monkeypatch.setitem(_runner.WORKER, "device_lost", None)
    calls = []

    def lost(job):
        calls.append(job[1])
        return {"index": job[1], "coverage": 0.0, "error": "RuntimeError: Error launching kernel: k on device cuda:0: "
                                                           "Warp CUDA error 700: an illegal memory access was encountered"}

    row = _runner.solve_then_release(lost, ({}, 4))
    assert calls == [4] and _runner.device_error(row) and _runner.resource_failure(row)
    row = _runner.solve_then_release(lost, ({}, 5))
    assert calls == [4] and row["index"] == 5 and row["error"].startswith(_runner.DEVICE_LOST)
    assert "illegal memory access" in row["error"] and _runner.resource_failure(row)
    assert not _runner.device_error({"index": 0, "error": "ValueError: off the table"})


def test_scenes_a_lost_worker_could_not_run_run_in_fresh_processes(tmp_path, capsys):
    """In a pool, the scenes drawn by a worker whose CUDA context was lost run again in fresh worker processes (not
    written as rows); the scene that met the error is written, left out of the summary, and solved by the next run."""
    rows = tmp_path / "rows.jsonl"
    settings = {"offset": 0, "marker": str(tmp_path / "met")}
    done = _runner.run_scenes(settings, range(8), rows, _device_lost_on_one, None, workers=2, progress=False)
    assert sorted(done) == [0, 2, 3, 4, 5, 6, 7] and all(done[i]["value"] == i * i for i in done)
    lines = [json.loads(l) for l in rows.read_text().splitlines()]
    assert not any(str(r.get("error", "")).startswith(_runner.DEVICE_LOST) for r in lines)
    assert sorted(r["index"] for r in lines) == list(range(8))  # one row per scene: scene 1's is its error
    err = capsys.readouterr().err
    assert "1 scene(s) failed for want of the machine" in err and "they run in fresh processes" in err
    done = _runner.run_scenes(settings, range(8), rows, _device_lost_on_one, None, workers=2, progress=False)
    assert sorted(done) == list(range(8)) and done[1]["value"] == 1
