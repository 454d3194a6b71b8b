"""Checkpoints as data: plain tensors and a JSON string, written atomically.

A checkpoint file is ``torch.save`` of a dict holding only tensors, strings, numbers,
lists and dicts of those, so it is read with ``torch.load(..., weights_only=True)``:
a file that would need to unpickle arbitrary objects (and so could run code) is
refused. Layout::

    {"format": "warp-sdf-checkpoint", "format_version": 1,
     "meta": "<JSON>",            # job, model spec, resolved config, dataset id and
                                  # manifest sha256, split, git commit, command line,
                                  # step, RNG states of python/numpy (JSON), metrics
     "model": {name: tensor},     # state_dict
     "optimizer": {...} | absent, # optimizer.state_dict() (tensors, numbers, lists)
     "rng": {"torch": uint8 tensor, "cuda": [uint8 tensor, ...]} | absent,
     "tensors": {name: tensor}}   # job data too large for JSON (e.g. split scene lists)

Writes go to a temporary file beside the target, are fsynced and ``os.replace``d, so
a kill leaves either the old or the new checkpoint, never half of one.
"""

from __future__ import annotations

import io
import json
import pickle
import random
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from warp_sdf.errors import UsageError
from warp_sdf.sim.storage import atomic_write_bytes

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "load_init",
    "rng_state",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "warp-sdf-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(UsageError):
    """A checkpoint file that cannot be used: missing, truncated, foreign, or not plain data."""


class Checkpoint(dict):
    """A loaded checkpoint: the dict above, with ``meta`` already parsed from JSON and ``path`` set."""

    path: str = ""

    @property
    def meta(self) -> dict:
        return self["meta"]


def rng_state() -> tuple[dict, dict]:
    """The process's RNG states: ``(json_part, tensor_part)`` for :func:`save_checkpoint`."""
    py = random.getstate()
    js = {"python": [py[0], list(py[1]), py[2]], "numpy": _jsonable(np.random.get_state(legacy=False))}
    tens: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tens["cuda"] = torch.cuda.get_rng_state_all()
    return js, tens


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def set_rng_state(js: dict | None, tens: dict | None) -> None:
    """Restore what :func:`rng_state` returned (either part may be None)."""
    if js:
        v, state, gauss = js["python"]
        random.setstate((v, tuple(state), gauss))
        st = dict(js["numpy"])
        st["state"] = {"key": np.asarray(st["state"]["key"], dtype=np.uint32), "pos": int(st["state"]["pos"])}
        np.random.set_state(st)
    if tens:
        torch.set_rng_state(tens["torch"])
        if "cuda" in tens and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(list(tens["cuda"]))


def save_checkpoint(path, meta: dict, model_state: dict, optimizer_state: dict | None = None,
                    rng: tuple[dict, dict] | None = None, tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write a checkpoint atomically (temporary file, fsync, ``os.replace``).

    Args:
        path: target file; its directory is created.
        meta: JSON-able metadata (no NaN: stored with ``allow_nan=False``).
        model_state: ``model.state_dict()`` (moved to the CPU here).
        optimizer_state: ``optimizer.state_dict()`` or None (a shipped, weights-only file).
        rng: :func:`rng_state` or None.
        tensors: extra named tensors.
    Returns:
        the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(meta)
    if rng is not None:
        meta["rng"] = rng[0]
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "meta": json.dumps(meta, sort_keys=True, allow_nan=False),
        "model": {k: v.detach().cpu() for k, v in model_state.items()},
        "tensors": {k: v.detach().cpu() for k, v in (tensors or {}).items()},
    }
    if optimizer_state is not None:
        payload["optimizer"] = _to_cpu(optimizer_state)
    if rng is not None:
        payload["rng"] = rng[1]
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())  # temp file, fsync, os.replace; mode 0666 less the umask
    return path


def _to_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def load_checkpoint(path, job: str | None = None) -> Checkpoint:
    """Read a checkpoint as data only (``torch.load(weights_only=True)``, on the CPU).

    Args:
        path: the file.
        job: if given, the checkpoint's ``meta["job"]`` must equal it (e.g. ``"dynamics"``).
    Returns:
        :class:`Checkpoint` with ``meta`` parsed.
    Raises:
        CheckpointError: naming the file: missing, a directory, truncated or not a torch
            zip file, a pickle that needs arbitrary objects (refused, never run), a
            torch file that is not a warp-sdf checkpoint, another format version or job.
    """
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: checkpoint not found")
    if p.is_dir():
        raise CheckpointError(f"{p}: is a directory, not a checkpoint file")
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise CheckpointError(f"{p}: cannot be read ({e.strerror or e})") from None
    if head[:2] != b"PK":
        # torch.save writes a zip archive; anything else is a legacy pickle or a foreign
        # file. weights_only would refuse a malicious pickle too, but say it plainly.
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.load(p, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise CheckpointError(f"{p}: refused: not a plain-data checkpoint (it would need to unpickle "
                                  f"arbitrary objects, which could run code){_unpickle_reason(e)}") from None
        except Exception:  # noqa: BLE001 - any parse failure of a non-zip file
            pass
        raise CheckpointError(f"{p}: not a warp-sdf checkpoint (not a torch zip archive)")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{p}: refused: not a plain-data checkpoint (it would need to unpickle "
                              f"arbitrary objects, which could run code){_unpickle_reason(e)}") from None
    except (RuntimeError, zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"{p}: truncated or corrupt checkpoint ({_first_line(e)})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a warp-sdf checkpoint (a torch file without format={CHECKPOINT_FORMAT!r})")
    if data.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint format_version {data.get('format_version')!r}, "
                              f"this warp-sdf reads {CHECKPOINT_VERSION}")
    try:
        meta = json.loads(data["meta"])
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{p}: checkpoint metadata is missing or not JSON ({e})") from None
    if job is not None and meta.get("job") != job:
        raise CheckpointError(f"{p}: a {meta.get('job')!r} checkpoint, but this command needs a {job!r} one")
    ck = Checkpoint(data)
    ck["meta"] = meta
    ck.path = str(p)
    return ck


def _unpickle_reason(e: BaseException) -> str:
    """The line of torch's weights-only error that names the refused global (not its advice)."""
    for line in str(e).splitlines():
        if "GLOBAL" in line or "Unsupported" in line:
            return ": " + line.strip()
    return ""


def _first_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return s[0].split(". ")[0] if s else type(e).__name__


def load_init(path, job: str, spec: dict, keys, flags: str, defaults: dict | None = None) -> tuple[Checkpoint, dict]:
    """A training job's ``--init``: the checkpoint, refused unless its model spec matches ``spec`` on ``keys``.

    Args:
        path: the checkpoint file.
        job: its job (``load_checkpoint``'s check).
        spec: this run's model spec.
        keys: the spec fields that must agree (lists and tuples alike).
        flags: the flags that set them, for the message.
        defaults: values of fields a checkpoint older than them was built with.
    Returns:
        ``(checkpoint, provenance)``: its path, sha256, step, dataset id and source, for the run's metadata.
    """
    from warp_sdf.sim.storage import sha256_file

    path = Path(path)
    ck = load_checkpoint(path, job=job)
    theirs = {**(defaults or {}), **(ck.meta.get("model_spec") or {})}
    norm = lambda v: json.loads(json.dumps(v, default=list))  # noqa: E731
    diff = [f"{k} {theirs.get(k)!r} vs {spec[k]!r}" for k in keys if norm(theirs.get(k)) != norm(spec[k])]
    if diff:
        raise UsageError(f"--init {path}: its model differs from this run's ({'; '.join(diff)}); give the same {flags}")
    m = ck.meta
    return ck, {"path": str(path.resolve()), "sha256": sha256_file(path), "step": m.get("step"),
                "dataset": (m.get("dataset") or {}).get("id"), "source": m.get("source")}
