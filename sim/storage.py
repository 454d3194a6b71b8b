"""On-disk dataset format: npz shards plus a ``manifest.json`` (see docs/datasets.md).

A dataset is a directory::

    DIR/
      manifest.json            format, kind, resolved config, seed, package versions,
                               and one entry (sha256, scene count, split) per finished shard
      shards/
        shard-00000.npz        numpy .npz (zip, deflate), no pickled objects
        shard-00001.npz
        ...

Each shard holds whole scenes. Arrays whose leading dimension counts scenes are
stored under ``scene.<name>``; arrays with one row per time step (ragged across
scenes) under ``step.<name>``, with ``step_offsets`` (``(n_scenes + 1,)`` int64)
saying that scene ``i`` owns rows ``step_offsets[i]:step_offsets[i+1]``. A 0-d
unicode array ``meta`` carries the shard's own identity (format, version,
dataset id, shard index, split) so a shard copied in from another dataset is
recognised even when its file name matches.

Writes are atomic: a shard is written to a hidden temporary file in the same
directory, flushed and fsync'ed, then moved to a staged name with :func:`os.replace`;
the parent moves it into place and rewrites the manifest the same way, as one step
that a signal cannot split (:meth:`DatasetWriter.record`). A shard
counts as done only once the manifest lists it with its checksum, so a run
killed at any point resumes by redoing the shards that are not listed, and a
reader never mistakes a half-written file for data.

Reader::

    ds = open_dataset("out/push")
    ds.kind, ds.config, ds.seed, len(ds)
    for scene in ds.scenes(split="train"):       # lazy: shards decoded as needed (LRU by bytes)
        scene["object_pose"]                      # (T, 3) for push datasets
    ds.array("scene.pusher_radius")               # concatenated over shards
    ds.verify()                                    # checksum every shard now
    pairs = ds.push_pairs(history=1)              # random access to training samples
    batch = pairs.read([3, 17, 5])                # dict of stacked arrays
    hs = ds.hang_samples(split="train")           # (scene, pose index) samples of a hang split
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import re
import tempfile
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from warp_sdf.errors import UsageError, WarpSdfError
from warp_sdf.sim.geometry import footprints_inside_box

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "DatasetError",
    "DatasetConflictError",
    "ShardError",
    "ShardInfo",
    "Dataset",
    "PushPairs",
    "HangSamples",
    "DEFAULT_CACHE_BYTES",
    "DatasetWriter",
    "write_shard",
    "dataset_id",
    "open_dataset",
    "package_versions",
    "source_revision",
    "shard_name",
    "sha256_file",
    "atomic_write_bytes",
    "json_safe",
    "dumps_json",
    "write_json",
]

FORMAT_NAME = "warp-sdf-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
_SHARD_RE = re.compile(r"^shard-(\d{5,})\.npz$")
_TMP_PREFIX = ".tmp-"


class DatasetError(WarpSdfError, RuntimeError):
    """A dataset directory cannot be used as asked (missing manifest, incomplete, corrupted, ...)."""


class DatasetConflictError(DatasetError, UsageError):
    """The output directory cannot take this dataset: it holds another one, or it cannot be created there."""


class ShardError(DatasetError):
    """A shard is corrupted, foreign, missing or of another format; ``.shard`` names it."""

    def __init__(self, shard: str, reason: str):
        super().__init__(f"shard {shard!r}: {reason}")
        self.shard = shard
        self.reason = reason


def shard_name(index: int) -> str:
    """File name of shard ``index`` (``shard-00012.npz``)."""
    if not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be a non-negative int, got {index!r}")
    return f"shard-{int(index):05d}.npz"


def sha256_file(path: str | os.PathLike, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk_bytes)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    # Make the rename itself durable; not every platform lets a directory be opened.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask (read from /proc where possible: setting it to read it is racy)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temp file in the same dir, fsync, os.replace.

    Readers see either the old file or the complete new one, never a prefix. The
    file gets the mode of an ordinary new file (0666 less the umask, e.g. 0644).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + path.name + ".", dir=path.parent)
    try:
        # mkstemp makes the file 0600; the result is an ordinary file: 0666 less the umask
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def package_versions() -> dict[str, str | None]:
    """Versions of the packages that shape a dataset (None where not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for key, dist in [
        ("warp", "warp-lang"),
        ("newton", "newton"),
        ("torch", "torch"),
        ("numpy", "numpy"),
        ("trimesh", "trimesh"),
        ("warp_sdf", "warp-sdf"),
    ]:
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    return out


def source_revision() -> dict[str, Any] | None:
    """The warp-sdf git commit the code runs from, and whether tracked files differ from it.

    None when the package is not inside a git checkout (an installed wheel).
    """
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        # a copy without .git (an installed tree on another machine): the commit it was
        # made from, when the caller says so
        commit = os.environ.get("WARP_SDF_COMMIT")
        return {"commit": commit, "dirty": None, "from": "WARP_SDF_COMMIT"} if commit else None
    return {"commit": commit, "dirty": bool(status.strip())}


def json_safe(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones, tuples as lists and NaN / inf floats as None.

    JSON has no NaN: ``json.dumps`` would write a bare ``NaN`` that other tools reject.
    """
    obj = _jsonable(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [json_safe(v) for v in obj]
    return obj


def dumps_json(obj: Any, indent: int | None = 1) -> str:
    """Strict JSON text of ``obj`` (:func:`json_safe`: NaN written as null), newline-terminated."""
    return json.dumps(json_safe(obj), indent=indent, sort_keys=False, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write :func:`dumps_json` of ``obj`` to ``path`` atomically, mode 0644 (umask).

    Raises:
        UsageError: the file cannot be created there (a parent is missing or is a file).
    """
    path = Path(path)
    try:
        atomic_write_bytes(path, dumps_json(obj).encode())
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as e:
        raise UsageError(f"cannot write {path}: {e.strerror or e}") from None


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _differences(a: Any, b: Any, prefix: str = "", limit: int = 6) -> str:
    """The fields in which two JSON-like values differ, as ``"config.dt: 0.1 != 0.2, seed: 0 != 1"``."""
    out: list[str] = []

    def visit(x, y, key):
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                visit(x.get(k, "<missing>"), y.get(k, "<missing>"), f"{key}.{k}" if key else str(k))
        elif _jsonable(x) != _jsonable(y):
            out.append(f"{key}: {json.dumps(_jsonable(x))} != {json.dumps(_jsonable(y))}")

    visit(a, b, prefix)
    more = f", and {len(out) - limit} more" if len(out) > limit else ""
    return ", ".join(out[:limit]) + more if out else "no field differs (an id from another format)"


def dataset_id(kind: str, config: Mapping[str, Any], seed: int) -> str:
    """Stable id (sha256 prefix) of what a dataset is: its kind, resolved config and seed."""
    blob = json.dumps({"kind": kind, "config": _jsonable(config), "seed": int(seed)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ShardInfo:
    """One finished shard as the manifest lists it."""

    name: str
    index: int
    split: str
    scene_count: int
    first_scene: int  # index of its first scene within its split
    sha256: str
    bytes: int


# ---------------------------------------------------------------------------- writing


def _encode_shard(meta: dict, scene: Mapping[str, np.ndarray], step: Mapping[str, np.ndarray] | None,
                  step_offsets: np.ndarray | None, compress: bool) -> bytes:
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta, sort_keys=True))}
    n = int(meta["scene_count"])
    for k, v in scene.items():
        v = np.asarray(v)
        if v.dtype == object:
            raise TypeError(f"scene array {k!r} has dtype object; only plain numeric/bool/str arrays are stored")
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"scene array {k!r} must have leading dimension scene_count={n}, got shape {v.shape}")
        arrays[f"scene.{k}"] = v
    if step:
        if step_offsets is None:
            raise ValueError("step_offsets is required when step arrays are given")
        off = np.asarray(step_offsets, dtype=np.int64)
        if off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0):
            raise ValueError(f"step_offsets must be a non-decreasing (scene_count+1,) array from 0, got {off}")
        arrays["step_offsets"] = off
        for k, v in step.items():
            v = np.asarray(v)
            if v.dtype == object:
                raise TypeError(f"step array {k!r} has dtype object")
            if v.ndim == 0 or v.shape[0] != off[-1]:
                raise ValueError(f"step array {k!r} must have {int(off[-1])} rows (step_offsets[-1]), got {v.shape}")
            arrays[f"step.{k}"] = v
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    return buf.getvalue()


def write_shard(root, dataset_id: str, kind: str, index: int, split: str, first_scene: int,
                scene: Mapping[str, np.ndarray], step: Mapping[str, np.ndarray] | None = None, step_offsets=None,
                compress: bool = True) -> dict:
    """Encode and atomically write shard ``index`` of dataset ``dataset_id`` under ``root/shards``.

    The file is written under a staged name (``.tmp-shard-NNNNN.npz``, never listed, removed when a
    run resumes); :meth:`DatasetWriter.record` moves it into place and lists it in one step that a
    signal cannot split, so an interrupted run never leaves a finished but unlisted shard.

    Args:
        scene: name -> array with leading dimension = scene count.
        step: name -> array with ``step_offsets[-1]`` rows (ragged per-step data), optional.
        step_offsets: ``(scene_count + 1,)`` int64 row offsets of each scene's steps.
    Returns:
        The manifest entry: name, index, split, first_scene, scene_count, sha256, bytes, and
        ``staged`` (the staged file's name, dropped from the manifest by ``record``).
    """
    if not scene:
        raise ValueError("scene must hold at least one array")
    n = len(next(iter(scene.values())))
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": dataset_id, "kind": kind,
            "index": int(index), "split": str(split), "first_scene": int(first_scene), "scene_count": int(n)}
    data = _encode_shard(meta, scene, step, step_offsets, compress)
    name = shard_name(index)
    staged = Path(root) / SHARD_DIR / (_TMP_PREFIX + name)
    atomic_write_bytes(staged, data)
    return {"name": name, "index": int(index), "split": str(split), "first_scene": int(first_scene),
            "scene_count": int(n), "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
            "staged": staged.name}


class DatasetWriter:
    """Creates or resumes a dataset directory; the parent process owns the manifest.

    Args:
        root: dataset directory (created if missing).
        kind: ``"push"`` or ``"hang"`` (any short name is accepted).
        config: resolved job config (dataclass or mapping); stored in the manifest.
        seed: the run's seed.
        planned_shards: number of shards the finished dataset will have.
        compress: deflate shards (smaller, slower to write).

    Raises:
        DatasetError: if ``root`` already holds a manifest of a different dataset
            (other kind, config or seed), so runs never mix.
    """

    def __init__(self, root, kind: str, config, seed: int, planned_shards: int, compress: bool = True,
                 extra: Mapping[str, Any] | None = None):
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"kind must be a non-empty str, got {kind!r}")
        if not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        if not isinstance(planned_shards, (int, np.integer)) or planned_shards < 1:
            raise ValueError(f"planned_shards must be a positive int, got {planned_shards!r}")
        self.root = Path(root)
        self.kind = kind
        self.config = _jsonable(config)
        self.seed = int(seed)
        self.compress = bool(compress)
        self.id = dataset_id(kind, self.config, self.seed)
        try:
            (self.root / SHARD_DIR).mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError):
            blocker = next((p for p in (self.root, *self.root.parents) if p.exists() and not p.is_dir()), self.root)
            raise DatasetConflictError(f"cannot create the dataset directory {self.root}: {blocker} is a file, "
                                       "not a directory; use another --out") from None
        except PermissionError as e:
            raise DatasetConflictError(f"cannot create the dataset directory {self.root}: permission denied "
                                       f"({e.filename})") from None
        mpath = self.root / MANIFEST
        if mpath.exists():
            manifest = _read_manifest(self.root)
            if manifest.get("id") != self.id:
                diff = _differences(
                    {"kind": manifest.get("kind"), "seed": manifest.get("seed"), "config": manifest.get("config")},
                    {"kind": kind, "seed": self.seed, "config": self.config})
                raise DatasetConflictError(
                    f"{self.root} already holds dataset {manifest.get('id')}, and this run is {self.id}, with a "
                    f"different kind, config or seed (stored != this run) in {diff}. Use another --out "
                    "directory, or rerun with the stored settings to resume."
                )
            self.manifest = manifest
        else:
            self.manifest = {
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "id": self.id,
                "kind": kind,
                "seed": self.seed,
                "config": self.config,
                "versions": package_versions(),
                "source": source_revision(),
                "planned_shards": int(planned_shards),
                "complete": False,
                "shards": {},
            }
            if extra:
                self.manifest.update(_jsonable(dict(extra)))
            self._write_manifest()
        self._remove_temporaries()

    def _remove_temporaries(self) -> None:
        # leftovers of a killed run: never valid, never listed
        for d in (self.root, self.root / SHARD_DIR):
            for p in d.glob(_TMP_PREFIX + "*"):
                try:
                    p.unlink()
                except FileNotFoundError:
                    pass

    def _write_manifest(self) -> None:
        text = json.dumps(json_safe(self.manifest), indent=1, sort_keys=True, allow_nan=False) + "\n"
        atomic_write_bytes(self.root / MANIFEST, text.encode())

    def is_done(self, index: int) -> bool:
        """Whether shard ``index`` is listed and its file's checksum matches."""
        name = shard_name(index)
        entry = self.manifest["shards"].get(name)
        path = self.root / SHARD_DIR / name
        return entry is not None and path.exists() and sha256_file(path) == entry["sha256"]

    def pending(self, indices) -> list[int]:
        """The shard indices among ``indices`` that still have to be generated."""
        return [i for i in indices if not self.is_done(i)]

    def write_shard_file(self, index: int, split: str, first_scene: int, scene: Mapping[str, np.ndarray],
                         step: Mapping[str, np.ndarray] | None = None, step_offsets=None) -> dict:
        """Write one shard file atomically; returns the manifest entry (not yet recorded).

        Call :meth:`record` afterwards. Worker processes call :func:`write_shard`
        directly (it touches only its own shard file, never the manifest).
        """
        return write_shard(self.root, self.id, self.kind, index, split, first_scene, scene, step, step_offsets,
                           self.compress)

    def record(self, entry: Mapping[str, Any]) -> None:
        """Move a finished shard's staged file into place and list it in the manifest.

        Ctrl-C and SIGTERM wait until both are done (they are raised right after), so the
        shard directory never holds a finished shard that the manifest does not list.
        """
        from warp_sdf._signals import interrupts_deferred

        sdir = self.root / SHARD_DIR
        staged = sdir / entry["staged"]
        if not staged.exists():
            raise ShardError(entry["name"], f"cannot be recorded: {staged.name} does not exist")
        with interrupts_deferred():
            os.replace(staged, sdir / entry["name"])
            _fsync_dir(sdir)
            self.manifest["shards"][entry["name"]] = {k: v for k, v in entry.items() if k not in ("name", "staged")}
            self._write_manifest()

    def add_run(self, info: Mapping[str, Any]) -> None:
        """Append one run's facts (workers, start time, source) to ``manifest["runs"]``."""
        entry = dict(info)
        entry.setdefault("source", source_revision())
        self.manifest.setdefault("runs", []).append(_jsonable(entry))
        self._write_manifest()

    def update_run(self, info: Mapping[str, Any]) -> None:
        """Update the last ``manifest["runs"]`` entry (e.g. with its wall time when it ends)."""
        runs = self.manifest.setdefault("runs", [{}])
        runs[-1].update(_jsonable(dict(info)))
        self._write_manifest()

    def finish(self, summary: Mapping[str, Any] | None = None) -> None:
        """Mark the dataset complete once every planned shard is listed."""
        listed = len(self.manifest["shards"])
        if listed != self.manifest["planned_shards"]:
            raise DatasetError(f"{self.root}: {listed} of {self.manifest['planned_shards']} shards written; not complete")
        self.manifest["complete"] = True
        if summary:
            self.manifest["summary"] = _jsonable(dict(summary))
        self._write_manifest()


# ---------------------------------------------------------------------------- reading


def _read_manifest(root: Path) -> dict:
    mpath = root / MANIFEST
    if not mpath.exists():
        raise DatasetError(f"{root} is not a warp-sdf dataset: {MANIFEST} is missing")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{mpath} is not valid JSON: {e}") from None
    if manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{mpath}: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{mpath}: format_version {manifest.get('format_version')!r} is not supported (this reader: {FORMAT_VERSION})"
        )
    return manifest


#: Default budget of decoded shard arrays a :class:`Dataset` keeps in memory [bytes].
DEFAULT_CACHE_BYTES = 1 << 30


class Dataset:
    """Read-only view of a dataset directory. Use :func:`open_dataset`.

    Shards are opened lazily and their checksum is verified the first time each
    is loaded (``verify="lazy"``), all at open time (``"eager"``), or never
    (``"none"``). A shard file that the manifest does not list, a listed one
    that is missing, a checksum mismatch, a shard whose embedded ``meta`` names
    another dataset, format or index: each raises :class:`ShardError` naming
    the shard.

    Decoded arrays are kept in a least-recently-used cache of at most
    ``cache_bytes`` (the entry in use always stays, however large). Arrays are
    decoded member by member: a reader that needs only a shard's poses never
    decompresses its SDFs. ``load_counts`` counts, per shard, how many times its
    file was opened to decode arrays (a measure of cache thrashing).

    A Dataset pickles without its cache or any open file (none is held between
    calls), so it can be handed to ``torch.utils.data.DataLoader`` workers; each
    worker reopens the shards it reads, lazily.

    Global scene ids: scene ``j`` of the ``k``-th listed shard (in shard index
    order) has id ``scene_start[k] + j``; they number the scenes of every split
    in one sequence. For a one-split dataset (push) the id is the scene's index in
    its split.
    """

    def __init__(self, root, verify: str = "lazy", allow_partial: bool = False,
                 cache_bytes: int = DEFAULT_CACHE_BYTES):
        if verify not in ("lazy", "eager", "none"):
            raise ValueError(f"verify must be 'lazy', 'eager' or 'none', got {verify!r}")
        if not isinstance(cache_bytes, (int, np.integer)) or cache_bytes < 0:
            raise ValueError(f"cache_bytes must be a non-negative int, got {cache_bytes!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset directory {self.root} does not exist")
        self.manifest = _read_manifest(self.root)
        if not self.manifest.get("complete") and not allow_partial:
            raise DatasetError(
                f"{self.root}: dataset is incomplete ({len(self.manifest['shards'])} of "
                f"{self.manifest.get('planned_shards')} shards); rerun the same datagen command to resume, "
                "or pass allow_partial=True"
            )
        self._verify = verify
        self._verified: set[str] = set()
        self.cache_bytes = int(cache_bytes)
        self._reset_cache()
        fields = {f.name for f in dataclasses.fields(ShardInfo)}
        infos = [ShardInfo(name=k, **{f: v[f] for f in fields if f != "name"}) for k, v in self.manifest["shards"].items()]
        infos.sort(key=lambda s: s.index)
        self.shards: list[ShardInfo] = infos
        self._position = {s.name: k for k, s in enumerate(infos)}
        self.scene_start = np.concatenate([[0], np.cumsum([s.scene_count for s in infos])]).astype(np.int64)
        self._check_listing()
        if verify == "eager":
            self.verify()

    def _reset_cache(self) -> None:
        self._cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._cache_used = 0
        self._meta_checked: set[str] = set()
        self._key_lists: dict[str, list[str]] = {}
        self.load_counts: dict[str, int] = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("_cache", "_cache_used", "_meta_checked", "_key_lists", "load_counts"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_cache()

    # manifest fields
    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def config(self) -> dict:
        return self.manifest["config"]

    @property
    def seed(self) -> int:
        return self.manifest["seed"]

    @property
    def versions(self) -> dict:
        return self.manifest["versions"]

    @property
    def task(self):
        """The task settings of a push or hang dataset (:class:`warp_sdf.sim.tasks.PushTask` /
        :class:`~warp_sdf.sim.tasks.HangTask`), read from its config: the grid X_h, ``dt``, ..."""
        from warp_sdf.sim.tasks import task_from_config

        return task_from_config(self.kind, self.config)

    @property
    def splits(self) -> list[str]:
        seen: list[str] = []
        for s in self.shards:
            if s.split not in seen:
                seen.append(s.split)
        return seen

    def __len__(self) -> int:
        return sum(s.scene_count for s in self.shards)

    def scene_count(self, split: str | None = None) -> int:
        return sum(s.scene_count for s in self._shards_of(split))

    def _shards_of(self, split: str | None) -> list[ShardInfo]:
        if split is None:
            return self.shards
        if split not in self.splits:
            raise ValueError(f"split must be one of {self.splits}, got {split!r}")
        return [s for s in self.shards if s.split == split]

    def _check_listing(self) -> None:
        sdir = self.root / SHARD_DIR
        listed = {s.name for s in self.shards}
        on_disk = {p.name for p in sdir.iterdir() if not p.name.startswith(_TMP_PREFIX)} if sdir.is_dir() else set()
        for name in sorted(on_disk - listed):
            raise ShardError(name, f"is in {sdir} but not listed in {MANIFEST} (foreign or from an unfinished run)")
        for name in sorted(listed - on_disk):
            raise ShardError(name, f"is listed in {MANIFEST} but missing from {sdir}")

    def verify(self) -> None:
        """Checksum every listed shard now; raise :class:`ShardError` on the first mismatch."""
        for s in self.shards:
            self._verify_one(s)

    def _verify_one(self, info: ShardInfo) -> None:
        if info.name in self._verified:
            return
        path = self.root / SHARD_DIR / info.name
        if not path.exists():
            raise ShardError(info.name, f"is listed in {MANIFEST} but missing")
        digest = sha256_file(path)
        if digest != info.sha256:
            raise ShardError(info.name, f"checksum mismatch (sha256 {digest[:12]}..., manifest {info.sha256[:12]}...): corrupted or replaced")
        self._verified.add(info.name)

    def _decode(self, info: ShardInfo, keys: set[str] | None) -> dict[str, np.ndarray]:
        """Decode the members ``keys`` (all when None) of one shard from its file."""
        if self._verify != "none":
            self._verify_one(info)
        path = self.root / SHARD_DIR / info.name
        self.load_counts[info.name] = self.load_counts.get(info.name, 0) + 1
        try:
            with np.load(path, allow_pickle=False) as z:
                files = set(z.files)
                if "meta" not in files:
                    raise ShardError(info.name, "has no 'meta' entry: not a warp-sdf shard")
                if info.name not in self._meta_checked:
                    self._check_meta(info, json.loads(str(z["meta"])))
                    self._meta_checked.add(info.name)
                want = files - {"meta"} if keys is None else set(keys)
                absent = want - files
                if absent:
                    raise KeyError(f"{sorted(absent)} not in shard {info.name}; keys: {sorted(files - {'meta'})}")
                return {k: z[k] for k in sorted(want)}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise ShardError(info.name, f"cannot be read as an npz shard: {e}") from None

    def _check_meta(self, info: ShardInfo, meta: dict) -> None:
        expect = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.manifest["id"],
                  "index": info.index, "split": info.split, "scene_count": info.scene_count}
        for k, v in expect.items():
            if meta.get(k) != v:
                raise ShardError(info.name, f"embedded meta {k}={meta.get(k)!r} but this dataset expects {v!r} (foreign shard)")

    def shard_keys(self, shard: str | int | ShardInfo) -> list[str]:
        """Names of the arrays stored in one shard (read from the zip directory, none decoded)."""
        info = self._info(shard)
        names = self._key_lists.get(info.name)
        if names is None:
            path = self.root / SHARD_DIR / info.name
            try:
                with zipfile.ZipFile(path) as z:
                    names = sorted(n[:-4] for n in z.namelist() if n.endswith(".npy") and n != "meta.npy")
            except (zipfile.BadZipFile, OSError) as e:
                raise ShardError(info.name, f"cannot be read as an npz shard: {e}") from None
            self._key_lists[info.name] = names
        return list(names)

    def arrays(self, shard: str | int | ShardInfo, keys=None) -> dict[str, np.ndarray]:
        """Some arrays of one shard, through the cache.

        Args:
            shard: shard name, index or :class:`ShardInfo`.
            keys: array names (``scene.x``, ``step.x``, ``step_offsets``); None for all.
        Returns:
            dict name -> array: the cache's own arrays (copy before writing into them;
            they are not made read-only because torch warns on such arrays).
        """
        info = self._info(shard)
        entry = self._cache.get(info.name, {})
        want = self.shard_keys(info) if keys is None else list(keys)
        missing = [k for k in want if k not in entry]
        if missing:
            new = self._decode(info, set(missing))
            self._cache_used += sum(v.nbytes for v in new.values())
            entry.update(new)
        self._cache[info.name] = entry
        self._cache.move_to_end(info.name)
        self._evict(keep=info.name)
        return {k: entry[k] for k in want}

    def is_cached(self, shard: str | int | ShardInfo, keys) -> bool:
        """Whether the arrays ``keys`` of one shard are in the cache (reading them decodes nothing)."""
        entry = self._cache.get(self._info(shard).name)
        return entry is not None and all(k in entry for k in keys)

    def _evict(self, keep: str) -> None:
        while self._cache_used > self.cache_bytes and len(self._cache) > 1:
            name = next(iter(self._cache))
            if name == keep:  # the entry in use is the most recent, so this means only it is left
                break
            dropped = self._cache.pop(name)
            self._cache_used -= sum(v.nbytes for v in dropped.values())

    def load_shard(self, shard: str | int | ShardInfo) -> dict[str, np.ndarray]:
        """All arrays of one shard as a dict (``scene.*``, ``step.*``, ``step_offsets``)."""
        return self.arrays(shard, None)

    def _info(self, shard) -> ShardInfo:
        if isinstance(shard, ShardInfo):
            return shard
        if isinstance(shard, (int, np.integer)):
            shard = shard_name(int(shard))
        k = self._position.get(shard)
        if k is None:
            raise ValueError(f"shard must name a listed shard, got {shard!r}")
        return self.shards[k]

    def scenes(self, split: str | None = None) -> Iterator[dict[str, Any]]:
        """Iterate scenes in order, one shard in memory at a time.

        Each scene is a dict: the ``scene.*`` entries indexed at the scene (prefix
        dropped), the ``step.*`` entries sliced to its rows (prefix dropped), plus
        ``split``, ``shard`` and ``index`` (position within its split).
        """
        for info in self._shards_of(split):
            arrays = self.load_shard(info)
            off = arrays.get("step_offsets")
            for i in range(info.scene_count):
                item: dict[str, Any] = {"split": info.split, "shard": info.name, "index": info.first_scene + i}
                for k, v in arrays.items():
                    if k.startswith("scene."):
                        item[k[6:]] = v[i]
                    elif k.startswith("step."):
                        item[k[5:]] = v[off[i]:off[i + 1]]
                yield item

    def array(self, key: str, split: str | None = None) -> np.ndarray:
        """One array concatenated over the shards of ``split`` (``scene.x`` or ``step.x``)."""
        parts = []
        for info in self._shards_of(split):
            if key not in self.shard_keys(info):
                raise KeyError(f"{key!r} not in shard {info.name}; keys: {self.shard_keys(info)}")
            parts.append(self.arrays(info, [key])[key])
        if not parts:
            raise ValueError(f"no shards in split {split!r}")
        return np.concatenate(parts, axis=0)

    # -- sample indices ------------------------------------------------------------------
    def push_pairs(self, history: int = 1) -> "PushPairs":
        """Index of the training samples of a push dataset (see :class:`PushPairs`)."""
        return PushPairs(self, history)

    def hang_samples(self, split: str | None = "train") -> "HangSamples":
        """Index of the (scene, pose) samples of one split of a hang dataset (see :class:`HangSamples`)."""
        return HangSamples(self, split)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, kind={self.kind!r}, scenes={len(self)}, shards={len(self.shards)})"


def open_dataset(root, verify: str = "lazy", allow_partial: bool = False,
                 cache_bytes: int = DEFAULT_CACHE_BYTES) -> Dataset:
    """Open a dataset directory for reading (see :class:`Dataset`)."""
    return Dataset(root, verify=verify, allow_partial=allow_partial, cache_bytes=cache_bytes)


# ---------------------------------------------------------------------------- sample indices


def _as_indices(indices, n: int, what: str) -> np.ndarray:
    idx = np.asarray(indices)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise ValueError(f"a boolean mask of {what} must have shape ({n},), got {idx.shape}")
        return np.flatnonzero(idx)
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise TypeError(f"indices of {what} must be a 1-D integer array or a boolean mask, got {idx.dtype} {idx.shape}")
    idx = idx.astype(np.int64, copy=False)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise IndexError(f"indices of {what} must be in [0, {n}), got [{idx.min()}, {idx.max()}]")
    return idx


class _SampleIndex:
    """Shared machinery of :class:`PushPairs` and :class:`HangSamples`.

    A sample lives in shard ``self._shard[i]`` (position in ``dataset.shards``) at
    local scene ``self._scene_local[i]``; ``scene_of[i]`` is its global scene id.
    Reads group a batch's indices by shard, so each shard's arrays are fetched
    once per batch, and return the samples in the order asked.
    """

    _what = "samples"

    def __len__(self) -> int:
        return len(self.scene_of)

    def _view(self, idx: np.ndarray):
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (len(self),) and k != "_keys":
                setattr(new, k, v[idx])
        return new

    def subset(self, indices):
        """A view on some samples (1-D integer indices into this index, or a boolean mask)."""
        return self._view(_as_indices(indices, len(self), self._what))

    def __getitem__(self, i):
        """``index[i]``: one sample's dict without the batch dimension; a sequence of ints reads a batch."""
        if isinstance(i, (int, np.integer)):
            n = len(self)
            if not -n <= i < n:
                raise IndexError(f"sample {i} out of range for {n} {self._what}")
            batch = self.read([int(i) % n])
            return {k: v[0] for k, v in batch.items()}
        return self.read(i)

    def shards_of(self) -> np.ndarray:
        """(N,) int: position in ``dataset.shards`` of each sample's shard."""
        return self._shard.copy()

    def shard_block_permutation(self, seed, shards_per_block: int = 2) -> np.ndarray:
        """A shuffled order of all samples that visits the shards in blocks.

        The shards are shuffled and cut into blocks of ``shards_per_block``; the
        samples of a block are shuffled among themselves and the blocks follow
        one another. Read in this order (e.g. as a DataLoader ``sampler``), a
        cache that holds one block's arrays (``cache_bytes`` above
        ``shards_per_block`` times a shard's decoded size) decodes every shard
        once per pass, however large the dataset.

        Args:
            seed: int or :class:`numpy.random.Generator`.
            shards_per_block: shards mixed together [>= 1].
        Returns:
            (N,) int64 permutation of ``range(len(self))``.
        """
        if not isinstance(shards_per_block, (int, np.integer)) or shards_per_block < 1:
            raise ValueError(f"shards_per_block must be a positive int, got {shards_per_block!r}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        present = np.unique(self._shard)
        order = rng.permutation(present)
        parts = []
        for b in range(0, len(order), shards_per_block):
            sel = np.flatnonzero(np.isin(self._shard, order[b:b + shards_per_block]))
            parts.append(rng.permutation(sel))
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def _groups(self, idx: np.ndarray, keys) -> list[tuple[int, np.ndarray]]:
        """(shard position, positions in the batch) for each shard the batch touches.

        Shards already in the dataset's cache come first, so that a batch which
        straddles two blocks of :meth:`shard_block_permutation` uses the old
        block's arrays before the new block's evict them.
        """
        shard = self._shard[idx]
        order = np.argsort(shard, kind="stable")
        bounds = np.flatnonzero(np.diff(shard[order])) + 1
        groups = [(int(shard[part[0]]), part) for part in np.split(order, bounds) if len(part)]
        ds = self.dataset
        groups.sort(key=lambda g: not ds.is_cached(ds.shards[g[0]], keys))
        return groups

    def read(self, indices) -> dict[str, np.ndarray]:  # pragma: no cover - overridden
        raise NotImplementedError


class PushPairs(_SampleIndex):
    """Training samples of a push dataset: rows ``t - history .. t`` of one push.

    A sample is the step ``t`` (object and pusher pose after it, contact during it)
    with the ``history`` rows before it, all of one push of one scene (same
    ``step.push_index``: the pusher jumps between pushes, so no sample spans two).
    The first row of a push is therefore never a sample's last row.

    Samples whose object footprint or pusher disc is not wholly inside the task
    grid X_h (``dataset.task.grid_lo`` .. ``grid_hi``) at any of the rows used are left
    out, since the rendered SDF would not hold the whole object there; ``skipped``
    counts them by reason (``object_outside_grid`` first, then
    ``pusher_outside_grid``), and ``candidates`` is the count before exclusion.

    Build with :meth:`Dataset.push_pairs`. ``read(indices)`` returns a dict of
    stacked arrays (B = len(indices)):

    * ``scene`` (B,) int64: global scene id; ``row`` (B,) int64: row of step t within its scene
    * ``sdf_object`` (B, H, W) f32: body-frame object SDF; ``sdf_pusher`` (B, H, W) f32
    * ``object_pose`` (B, history + 1, 3) f32 [x, y, theta], rows t - history .. t
    * ``pusher_xy`` (B, history + 1, 2) f32 [m], same rows
    * ``contact`` (B,) bool: pusher and object touched during step t
    * ``footprint`` (B, 8, 2) f32 (NaN-padded), ``footprint_count`` (B,) int32
    * ``pusher_radius`` (B,) f32 [m]

    Picklable (the dataset reopens lazily in a DataLoader worker).
    """

    _what = "push pairs"
    _STEP_KEYS = ("step_offsets", "step.push_index", "step.object_pose", "step.pusher_xy", "step.contact")
    _SCENE_KEYS = ("scene.footprint", "scene.footprint_count", "scene.pusher_radius")
    _SDF_KEYS = ("scene.sdf_object", "scene.sdf_pusher")

    def __init__(self, dataset: Dataset, history: int = 1):
        if dataset.kind != "push":
            raise DatasetError(f"{dataset.root} is a {dataset.kind!r} dataset; push pairs need a push dataset")
        if isinstance(history, bool) or not isinstance(history, (int, np.integer)) or history < 1:
            raise ValueError(f"history must be a positive int (rows before step t), got {history!r}")
        self.dataset = dataset
        self.history = h = int(history)
        task = dataset.task
        lo, hi = np.asarray(task.grid_lo, np.float64), np.asarray(task.grid_hi, np.float64)
        shard_l, row_l, scene_l, scene_g = [], [], [], []
        skipped = {"object_outside_grid": 0, "pusher_outside_grid": 0}
        candidates = 0
        for k, info in enumerate(dataset.shards):
            a = dataset.arrays(info, self._STEP_KEYS + self._SCENE_KEYS)
            off = a["step_offsets"]
            rows = int(off[-1])
            if rows == 0:
                continue
            scene_of_row = np.searchsorted(off, np.arange(rows), side="right") - 1
            push = a["step.push_index"].astype(np.int64)
            new_run = np.ones(rows, bool)
            new_run[1:] = (scene_of_row[1:] != scene_of_row[:-1]) | (push[1:] != push[:-1])
            run_start = np.maximum.accumulate(np.where(new_run, np.arange(rows), 0))
            valid = np.arange(rows) - run_start >= h
            candidates += int(valid.sum())
            obj_in = footprints_inside_box(a["step.object_pose"], a["scene.footprint"][scene_of_row],
                                       a["scene.footprint_count"][scene_of_row], lo, hi)
            r = a["scene.pusher_radius"][scene_of_row].astype(np.float64)[:, None]
            pxy = a["step.pusher_xy"].astype(np.float64)
            pus_in = np.all((pxy - r >= lo) & (pxy + r <= hi), axis=1)
            obj_ok, pus_ok = obj_in.copy(), pus_in.copy()
            for j in range(1, h + 1):
                obj_ok[j:] &= obj_in[:-j]
                pus_ok[j:] &= pus_in[:-j]
            skipped["object_outside_grid"] += int((valid & ~obj_ok).sum())
            skipped["pusher_outside_grid"] += int((valid & obj_ok & ~pus_ok).sum())
            t = np.flatnonzero(valid & obj_ok & pus_ok)
            shard_l.append(np.full(len(t), k, np.int32))
            row_l.append(t.astype(np.int64))
            scene_l.append(scene_of_row[t].astype(np.int32))
            scene_g.append(dataset.scene_start[k] + scene_of_row[t])
        cat = (lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt))
        self._shard = cat(shard_l, np.int32)
        self._row = cat(row_l, np.int64)
        self._scene_local = cat(scene_l, np.int32)
        self.scene_of = cat(scene_g, np.int64)
        self.skipped = skipped
        self.candidates = candidates

    def read(self, indices) -> dict[str, np.ndarray]:
        """The samples ``indices`` (1-D ints into this index) as a dict of stacked arrays (see the class)."""
        idx = _as_indices(indices, len(self), self._what)
        b, h = len(idx), self.history
        ds = self.dataset
        out = None
        keys = self._STEP_KEYS + self._SCENE_KEYS + self._SDF_KEYS
        for k, pos in self._groups(idx, keys):
            info = ds.shards[k]
            a = ds.arrays(info, keys)
            sel = idx[pos]
            t = self._row[sel]
            rows = t[:, None] + np.arange(-h, 1)[None, :]
            s = self._scene_local[sel]
            if out is None:
                out = {
                    "scene": np.zeros(b, np.int64),
                    "row": np.zeros(b, np.int64),
                    "sdf_object": np.zeros((b, *a["scene.sdf_object"].shape[1:]), a["scene.sdf_object"].dtype),
                    "sdf_pusher": np.zeros((b, *a["scene.sdf_pusher"].shape[1:]), a["scene.sdf_pusher"].dtype),
                    "object_pose": np.zeros((b, h + 1, 3), a["step.object_pose"].dtype),
                    "pusher_xy": np.zeros((b, h + 1, 2), a["step.pusher_xy"].dtype),
                    "contact": np.zeros(b, bool),
                    "footprint": np.zeros((b, *a["scene.footprint"].shape[1:]), a["scene.footprint"].dtype),
                    "footprint_count": np.zeros(b, a["scene.footprint_count"].dtype),
                    "pusher_radius": np.zeros(b, a["scene.pusher_radius"].dtype),
                }
            out["scene"][pos] = self.scene_of[sel]
            out["row"][pos] = t - a["step_offsets"][s]
            out["sdf_object"][pos] = a["scene.sdf_object"][s]
            out["sdf_pusher"][pos] = a["scene.sdf_pusher"][s]
            out["object_pose"][pos] = a["step.object_pose"][rows]
            out["pusher_xy"][pos] = a["step.pusher_xy"][rows]
            out["contact"][pos] = a["step.contact"][t]
            out["footprint"][pos] = a["scene.footprint"][s]
            out["footprint_count"][pos] = a["scene.footprint_count"][s]
            out["pusher_radius"][pos] = a["scene.pusher_radius"][s]
        if out is None:
            raise ValueError("read() needs at least one index")
        return out

    def __repr__(self) -> str:
        return (f"PushPairs({len(self)} samples of {self.dataset.root}, history={self.history}, "
                f"skipped={self.skipped})")


class HangSamples(_SampleIndex):
    """The (scene, pose index) samples of one split of a hang dataset.

    Build with :meth:`Dataset.hang_samples` (``split=None``: every split).
    ``read(indices)`` returns a dict of stacked arrays (B = len(indices)):

    * ``scene`` (B,) int64 global scene id, ``pose_index`` (B,) int64 in [0, P)
    * ``sdf_mug`` (B, *grid) f32: the mug in its own frame on the scene grid
      shifted to its centre, as stored (render it at ``mug_pose`` with
      :func:`warp_sdf.sim.tasks.mug_grid_pose`); ``sdf_hook`` (B, *grid) f32, world frame
    * ``mug_pose`` (B, 7) f32 [x, y, z, qx, qy, qz, qw] start pose
    * ``success`` (B,) bool, ``collision_free`` (B,) bool, and ``by_handle`` (B,)
      bool where the dataset stores it
    * ``grid_lo``, ``grid_hi`` (B, 3) f32: the scene's grid X_h [m]

    Picklable (the dataset reopens lazily in a DataLoader worker).
    """

    _what = "hang samples"
    _SMALL_KEYS = ("scene.mug_pose", "scene.success", "scene.collision_free", "scene.grid_lo", "scene.grid_hi")
    _SDF_KEYS = ("scene.sdf_mug", "scene.sdf_hook")

    def __init__(self, dataset: Dataset, split: str | None = "train"):
        if dataset.kind != "hang":
            raise DatasetError(f"{dataset.root} is a {dataset.kind!r} dataset; hang samples need a hang dataset")
        self.dataset = dataset
        self.split = split
        infos = dataset._shards_of(split)
        shard_l, scene_l, pose_l, scene_g = [], [], [], []
        self._keys = None
        for info in infos:
            k = dataset._position[info.name]
            keys = set(dataset.shard_keys(info))
            has = "scene.by_handle" in keys
            if self._keys is None:
                self._keys = self._SMALL_KEYS + self._SDF_KEYS + (("scene.by_handle",) if has else ())
            elif has != ("scene.by_handle" in self._keys):
                raise DatasetError(f"{info.name}: some shards store scene.by_handle and others do not")
            p = dataset.arrays(info, ["scene.success"])["scene.success"].shape[1]
            n = info.scene_count
            shard_l.append(np.full(n * p, k, np.int32))
            scene_l.append(np.repeat(np.arange(n, dtype=np.int32), p))
            pose_l.append(np.tile(np.arange(p, dtype=np.int64), n))
            scene_g.append(dataset.scene_start[k] + np.repeat(np.arange(n, dtype=np.int64), p))
        cat = (lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt))
        self._shard = cat(shard_l, np.int32)
        self._scene_local = cat(scene_l, np.int32)
        self.pose_index = cat(pose_l, np.int64)
        self.scene_of = cat(scene_g, np.int64)
        self._keys = self._keys or ()

    @property
    def has_by_handle(self) -> bool:
        """Whether the dataset stores the ``by_handle`` label."""
        return "scene.by_handle" in self._keys

    def read(self, indices) -> dict[str, np.ndarray]:
        """The samples ``indices`` (1-D ints into this index) as a dict of stacked arrays (see the class)."""
        idx = _as_indices(indices, len(self), self._what)
        b = len(idx)
        ds = self.dataset
        out = None
        for k, pos in self._groups(idx, self._keys):
            a = ds.arrays(ds.shards[k], self._keys)
            sel = idx[pos]
            s, p = self._scene_local[sel], self.pose_index[sel]
            if out is None:
                out = {"scene": np.zeros(b, np.int64), "pose_index": np.zeros(b, np.int64)}
                for key in self._keys:
                    v = a[key]
                    tail = v.shape[2:] if key in ("scene.mug_pose", "scene.success", "scene.collision_free",
                                                  "scene.by_handle") else v.shape[1:]
                    out[key[6:]] = np.zeros((b, *tail), v.dtype)
            out["scene"][pos] = self.scene_of[sel]
            out["pose_index"][pos] = p
            for key in ("scene.mug_pose", "scene.success", "scene.collision_free", "scene.by_handle"):
                if key in self._keys:
                    out[key[6:]][pos] = a[key][s, p]
            for key in ("scene.sdf_mug", "scene.sdf_hook", "scene.grid_lo", "scene.grid_hi"):
                out[key[6:]][pos] = a[key][s]
        if out is None:
            raise ValueError("read() needs at least one index")
        return out

    def __repr__(self) -> str:
        return f"HangSamples({len(self)} samples of {self.dataset.root}, split={self.split!r})"
