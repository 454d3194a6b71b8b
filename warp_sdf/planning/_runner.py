"""Running evaluation scenes: in-process, in spawned workers or as Ray tasks, each result
appended (fsync) to a JSONL file as it finishes, so that an interrupted evaluation resumes.

Shared by ``warp-sdf eval push-plan`` and ``eval hang-plan``. A row carries the
evaluation's settings and their key, and the code's commit (``source``: ``sim.storage.source_revision``);
a file holding rows of other settings is refused.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

from warp_sdf.errors import UsageError

__all__ = ["settings_key", "read_rows", "read_done", "resource_failure", "device_error", "run_scenes", "WORKER", "init_worker"]

#: per-process state of an evaluation's worker: ``model_name`` (set by :func:`init_worker`),
#: and whatever the scene function caches there (its loaded model, an open dataset)
WORKER: dict = {}


def init_worker(model: str | None, threads: int) -> None:
    """Prepare a process for scenes: Ctrl-C left to the parent, Warp quiet, torch threads, the model's name."""
    import signal

    import torch

    from warp_sdf._quiet import init_warp

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    init_warp()
    torch.set_num_threads(max(1, int(threads)))
    WORKER.clear()
    WORKER["model_name"] = model


def release_device_memory() -> None:
    """Give the GPU memory this process's caching allocator holds unused back to the card: garbage first
    (a scene's problems and graphs), then ``torch.cuda.empty_cache()``. Otherwise each of the planner processes
    sharing one card keeps the peak of every scene it ran in torch's cache, where its siblings cannot use it.
    No-op where CUDA was never initialised."""
    import gc

    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized() and not WORKER.get("device_lost"):
        gc.collect()
        try:
            torch.cuda.empty_cache()
        except RuntimeError as e:  # e.g. a sticky CUDA error: the scene's row is still a result
            import warnings

            warnings.warn(f"could not empty torch's CUDA cache after a scene: {e}", RuntimeWarning, stacklevel=2)


#: a scene whose row is a :func:`resource_failure` (out of memory: planners sharing a card or a machine) runs again
#: in the same process this many times, after giving the memory back and waiting RESOURCE_BACKOFF_S seconds times
#: the attempt (the siblings' peaks pass); its last row is kept, and a later run of the evaluation retries it anyway
RESOURCE_RETRIES = 2
RESOURCE_BACKOFF_S = 20.0


def solve_then_release(solve: Callable[[tuple], dict], job: tuple) -> dict:
    """``solve(job)``, then :func:`release_device_memory` (what each scene of :func:`run_scenes` runs); a row that
    records running out of memory is solved again up to :data:`RESOURCE_RETRIES` times (the row says how often:
    ``resource_retries``)."""
    import time

    if WORKER.get("device_lost"):  # every launch of this process fails now: not a result, the scene runs again later
        return {"index": int(job[1]), "error": f"{DEVICE_LOST}: this worker's CUDA context was lost in an earlier "
                f"scene ({WORKER['device_lost']}); the scene was not run"}
    for attempt in range(RESOURCE_RETRIES + 1):
        try:
            row = solve(job)
        finally:
            release_device_memory()
        if device_error(row):  # a sticky error: retrying in this process would fail at once
            WORKER["device_lost"] = str(row.get("error")).splitlines()[0][:160]
            break
        if not resource_failure(row) or attempt == RESOURCE_RETRIES:
            break
        time.sleep(RESOURCE_BACKOFF_S * (attempt + 1))
    return dict(row, resource_retries=attempt) if attempt else row


#: pools of fresh worker processes an evaluation runs at most, one after another, for the scenes that workers whose
#: CUDA context was lost could not run (:func:`run_scenes`)
DEVICE_ROUNDS = 3
#: the error of the rows a worker gives, without running them, for scenes after its CUDA context was lost
DEVICE_LOST = "DeviceLost"
#: words of the errors after which a process's CUDA context is lost for good (every later launch fails:
#: "sticky" errors); seen 2026-12-24 on an H200, the shooting's CUDA graph with F_flow
STICKY_DEVICE_ERRORS = ("illegal memory access", "cudaErrorIllegalAddress", "unspecified launch failure",
                        "misaligned address", "device-side assert", "CUDA error 700")


def device_error(row: dict) -> bool:
    """Whether a row records a sticky CUDA error (:data:`STICKY_DEVICE_ERRORS`) or a scene skipped after one."""
    err = str(row.get("error") or "")
    return err.startswith(DEVICE_LOST) or any(w.lower() in err.lower() for w in STICKY_DEVICE_ERRORS)


def settings_key(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def read_rows(path: Path):
    """``(line number, row)`` of each row of a scenes JSONL file; blank lines and a line cut by an
    interruption (not valid JSON: that scene runs again) are skipped."""
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            yield n, json.loads(line)
        except json.JSONDecodeError:
            continue


def resource_failure(row: dict) -> bool:
    """Whether a row records a failure of the machine rather than of the scene (out of memory, e.g. a
    card shared by too many workers; a lost CUDA context, :func:`device_error`): such a scene runs again on
    resume."""
    err = str(row.get("error") or "")
    return (err.startswith(("OutOfMemoryError", "MemoryError")) or "out of memory" in err.lower()
            or device_error(row))


def _last_rows(path: Path, key: str, also: tuple = ()) -> dict:
    """``index -> last row`` of each scene in ``path`` (a cut last line is skipped); refuses rows of
    other settings (``also``: further keys that count as the same settings)."""
    last = {}
    if not path.exists():
        return last
    for n, row in read_rows(path):
        if row.get("key") != key and row.get("key") not in also:
            raise UsageError(f"{path}: line {n} is from an evaluation with other settings ({row.get('settings')}); "
                             "use another --json or delete the file")
        last[int(row["index"])] = row
    return last


def read_done(path: Path, key: str, also: tuple = ()) -> dict:
    """``index -> row`` of the finished scenes in ``path`` (the last row of an index counts; a cut last
    line is skipped: it runs again; so does a scene whose last row is a :func:`resource_failure`);
    ``also``: further keys whose rows count as the same settings (an earlier spelling of them)."""
    return _finished(_last_rows(path, key, also))


def _finished(last: dict) -> dict:
    """The scenes of ``index -> last row`` that are done (not a :func:`resource_failure`)."""
    return {i: r for i, r in last.items() if not resource_failure(r)}


def run_scenes(settings: dict, indices, rows_path: Path, solve: Callable[[tuple], dict], model: str | None, *,
               workers: int = 1, use_ray: bool = False, also_keys: tuple = (), threads: int | None = None,
               progress: bool = True, desc: str = "eval", postfix: Callable[[dict, dict], dict] | None = None) -> dict:
    """Solve every scene index not yet in ``rows_path``; returns ``index -> row`` of all finished ones.

    Args:
        solve: ``solve((settings, index)) -> row`` (a dict with ``index``); a picklable
            module-level function for workers; it finds ``WORKER["model_name"]``.
        model: the model name or checkpoint each process loads (None: the shipped default).
        also_keys: keys of earlier spellings of ``settings`` whose rows resume this evaluation (:func:`read_done`).
        threads: torch threads per process (default: every core with one worker, one per worker process;
            two evaluations side by side on one machine want ``cores // 2`` each, or they oversubscribe it).
        postfix: ``postfix(done, row) -> dict`` for the progress bar.
    """
    import sys

    from warp_sdf.sim.storage import source_revision

    key = settings_key(settings)
    # each row says which code made it: an evaluation resumed across commits holds rows of several
    source = source_revision()
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    last = _last_rows(rows_path, key, also_keys)
    done = _finished(last)
    todo = [int(i) for i in indices if int(i) not in done]
    if done:
        print(f"{desc}: {len(done)} scene(s) already in {rows_path}, {len(todo)} to go", file=sys.stderr)
    retried = sorted(i for i in last if i not in done)
    if retried:
        print(f"{desc}: {len(retried)} scene(s) failed for want of the machine before (out of memory, a lost CUDA "
              f"context) and run again: {retried[:10]}"
              f"{' ...' if len(retried) > 10 else ''}", file=sys.stderr)
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=desc, unit="scene", dynamic_ncols=True)

    def record(row):
        from warp_sdf.sim.storage import json_safe

        row = dict(row, key=key, settings=settings, source=source)
        with open(rows_path, "a") as f:
            f.write(json.dumps(json_safe(row), allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if resource_failure(row):  # not a result: the scene is missing from this run's summary and runs again
            failed.append(int(row["index"]))
        else:
            done[int(row["index"])] = row
        if bar is not None:
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(**postfix(done, row))

    failed = []
    jobs = [(settings, i) for i in todo]
    solve = functools.partial(solve_then_release, solve)  # picklable for the pool where ``solve`` is
    try:
        if not jobs:
            pass
        elif use_ray:
            import ray

            if not ray.is_initialized():
                ray.init(include_dashboard=False, log_to_driver=False,
                         **({} if os.environ.get("RAY_ADDRESS") else {"num_cpus": max(1, workers)}))

            @ray.remote(num_cpus=1)
            def remote(job, _state={}):
                if not _state:
                    init_worker(model, 1)
                    _state["ready"] = True
                return solve(job)

            inflight, queue = [], list(jobs)
            while queue or inflight:
                while queue and len(inflight) < max(1, workers):
                    inflight.append(remote.remote(queue.pop(0)))
                ready, inflight = ray.wait(inflight, num_returns=1)
                for ref in ready:
                    record(ray.get(ref))
        elif workers == 1:
            import signal

            init_worker(model, threads or max(1, os.cpu_count() or 1))
            signal.signal(signal.SIGINT, signal.default_int_handler)
            for job in jobs:
                record(solve(job))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            from warp_sdf._signals import sigterm_as_interrupt

            # a worker whose CUDA context is lost gives DeviceLost rows for the scenes it draws after (not run):
            # those run again in a fresh pool, up to DEVICE_ROUNDS pools in all; the last pool's are recorded
            for round_ in range(DEVICE_ROUNDS):
                lost = []
                with sigterm_as_interrupt(), ctx.Pool(processes=min(workers, len(jobs)), initializer=init_worker,
                                                      initargs=(model, threads or 1)) as pool:
                    for row in pool.imap_unordered(solve, jobs):
                        if str(row.get("error") or "").startswith(DEVICE_LOST) and round_ + 1 < DEVICE_ROUNDS:
                            lost.append(int(row["index"]))
                        else:
                            record(row)
                if not lost:
                    break
                print(f"{desc}: {len(lost)} scene(s) were not run by a worker whose CUDA context was lost; "
                      f"they run in fresh processes", file=sys.stderr)
                jobs = [(settings, i) for i in sorted(lost)]
    finally:
        if bar is not None:
            bar.close()
    if failed:
        print(f"{desc}: {len(failed)} scene(s) failed for want of the machine (out of memory, a lost CUDA context) "
              f"and are not in the summary: {sorted(failed)[:10]}"
              f"{' ...' if len(failed) > 10 else ''}; run the same command again to retry them", file=sys.stderr)
    return done
