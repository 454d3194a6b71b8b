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
directory, flushed and fsync'ed, then moved into place with :func:`os.replace`;
the manifest is rewritten the same way after every finished shard. A shard
counts as done only once the manifest lists it with its checksum, so a run
killed at any point resumes by redoing the shards that are not listed, and a
reader never mistakes a half-written file for data.

Reader::

    ds = open_dataset("out/push")
    ds.kind, ds.config, ds.seed, len(ds)
    for scene in ds.scenes(split="train"):       # lazy: one shard in memory at a time
        scene["object_pose"]                      # (T, 3) for push datasets
    ds.array("scene.pusher_radius")               # concatenated over shards
    ds.verify()                                    # checksum every shard now
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "DatasetError",
    "ShardError",
    "ShardInfo",
    "Dataset",
    "DatasetWriter",
    "write_shard",
    "dataset_id",
    "open_dataset",
    "package_versions",
    "source_revision",
    "shard_name",
    "sha256_file",
    "atomic_write_bytes",
]

FORMAT_NAME = "warp-sdf-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
_SHARD_RE = re.compile(r"^shard-(\d{5,})\.npz$")
_TMP_PREFIX = ".tmp-"


class DatasetError(RuntimeError):
    """A dataset directory cannot be used as asked (missing manifest, config mismatch, ...)."""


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


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temp file in the same dir, fsync, os.replace.

    Readers see either the old file or the complete new one, never a prefix.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + path.name + ".", dir=path.parent)
    try:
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
        return None
    return {"commit": commit, "dirty": bool(status.strip())}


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

    Args:
        scene: name -> array with leading dimension = scene count.
        step: name -> array with ``step_offsets[-1]`` rows (ragged per-step data), optional.
        step_offsets: ``(scene_count + 1,)`` int64 row offsets of each scene's steps.
    Returns:
        The manifest entry: name, index, split, first_scene, scene_count, sha256, bytes.
    """
    if not scene:
        raise ValueError("scene must hold at least one array")
    n = len(next(iter(scene.values())))
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": dataset_id, "kind": kind,
            "index": int(index), "split": str(split), "first_scene": int(first_scene), "scene_count": int(n)}
    data = _encode_shard(meta, scene, step, step_offsets, compress)
    path = Path(root) / SHARD_DIR / shard_name(index)
    atomic_write_bytes(path, data)
    return {"name": path.name, "index": int(index), "split": str(split), "first_scene": int(first_scene),
            "scene_count": int(n), "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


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
        (self.root / SHARD_DIR).mkdir(parents=True, exist_ok=True)
        mpath = self.root / MANIFEST
        if mpath.exists():
            manifest = _read_manifest(self.root)
            if manifest.get("id") != self.id:
                raise DatasetError(
                    f"{self.root} already holds dataset {manifest.get('id')} (kind={manifest.get('kind')!r}, "
                    f"seed={manifest.get('seed')}); this run is {self.id} (kind={kind!r}, seed={self.seed}) with "
                    "a different kind, config or seed. Use another --out directory."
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
        atomic_write_bytes(self.root / MANIFEST, (json.dumps(self.manifest, indent=1, sort_keys=True) + "\n").encode())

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
        """List a finished shard in the manifest (atomically rewritten)."""
        path = self.root / SHARD_DIR / entry["name"]
        if not path.exists():
            raise ShardError(entry["name"], "cannot be recorded: file does not exist")
        self.manifest["shards"][entry["name"]] = {k: v for k, v in entry.items() if k != "name"}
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


class Dataset:
    """Read-only view of a dataset directory. Use :func:`open_dataset`.

    Shards are opened lazily and their checksum is verified the first time each
    is loaded (``verify="lazy"``), all at open time (``"eager"``), or never
    (``"none"``). A shard file that the manifest does not list, a listed one
    that is missing, a checksum mismatch, a shard whose embedded ``meta`` names
    another dataset, format or index: each raises :class:`ShardError` naming
    the shard.
    """

    def __init__(self, root, verify: str = "lazy", allow_partial: bool = False, cache_shards: int = 2):
        if verify not in ("lazy", "eager", "none"):
            raise ValueError(f"verify must be 'lazy', 'eager' or 'none', got {verify!r}")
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
        self._cache: dict[str, dict[str, np.ndarray]] = {}
        self._cache_size = max(1, int(cache_shards))
        fields = {f.name for f in dataclasses.fields(ShardInfo)}
        infos = [ShardInfo(name=k, **{f: v[f] for f in fields if f != "name"}) for k, v in self.manifest["shards"].items()]
        infos.sort(key=lambda s: s.index)
        self.shards: list[ShardInfo] = infos
        self._check_listing()
        if verify == "eager":
            self.verify()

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

    def load_shard(self, shard: str | int | ShardInfo) -> dict[str, np.ndarray]:
        """All arrays of one shard as a dict (``scene.*``, ``step.*``, ``step_offsets``)."""
        info = self._info(shard)
        if info.name in self._cache:
            return self._cache[info.name]
        if self._verify != "none":
            self._verify_one(info)
        path = self.root / SHARD_DIR / info.name
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise ShardError(info.name, f"cannot be read as an npz shard: {e}") from None
        if "meta" not in arrays:
            raise ShardError(info.name, "has no 'meta' entry: not a warp-sdf shard")
        meta = json.loads(str(arrays.pop("meta")))
        expect = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.manifest["id"],
                  "index": info.index, "split": info.split, "scene_count": info.scene_count}
        for k, v in expect.items():
            if meta.get(k) != v:
                raise ShardError(info.name, f"embedded meta {k}={meta.get(k)!r} but this dataset expects {v!r} (foreign shard)")
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[info.name] = arrays
        return arrays

    def _info(self, shard) -> ShardInfo:
        if isinstance(shard, ShardInfo):
            return shard
        if isinstance(shard, (int, np.integer)):
            shard = shard_name(int(shard))
        for s in self.shards:
            if s.name == shard:
                return s
        raise ValueError(f"shard must name a listed shard, got {shard!r}")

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
            arrays = self.load_shard(info)
            if key not in arrays:
                raise KeyError(f"{key!r} not in shard {info.name}; keys: {sorted(arrays)}")
            parts.append(arrays[key])
        if not parts:
            raise ValueError(f"no shards in split {split!r}")
        return np.concatenate(parts, axis=0)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, kind={self.kind!r}, scenes={len(self)}, shards={len(self.shards)})"


def open_dataset(root, verify: str = "lazy", allow_partial: bool = False) -> Dataset:
    """Open a dataset directory for reading (see :class:`Dataset`)."""
    return Dataset(root, verify=verify, allow_partial=allow_partial)
