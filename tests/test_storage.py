"""Dataset storage: round trip, atomic writes, resume bookkeeping, corrupted/foreign shard detection."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field

import numpy as np
import pytest

from warp_sdf.sim import storage


@dataclass
class _Cfg:
    name: str = "unit"
    scenes_per_shard: int = 3
    grid_shape: tuple = (5, 4)
    splits: dict = field(default_factory=lambda: {"train": 5})


def _random_shard(rng, n):
    lengths = rng.integers(1, 7, size=n)
    off = np.concatenate([[0], np.cumsum(lengths)])
    scene = {"sdf": rng.standard_normal((n, 5, 4)).astype(np.float32), "radius": rng.uniform(0.01, 0.03, n),
             "kind": np.array(["box" if v else "l_shape" for v in rng.integers(0, 2, n)])}
    step = {"pose": rng.standard_normal((off[-1], 3)), "contact": rng.integers(0, 2, off[-1]).astype(bool)}
    return scene, step, off


def _write(root, seed=3, n_shards=2, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    w = storage.DatasetWriter(root, "unit", _Cfg(), seed, planned_shards=n_shards)
    written = []
    first = 0
    for k in range(n_shards):
        n = 3 if k < n_shards - 1 else 2
        scene, step, off = _random_shard(rng, n)
        w.record(w.write_shard_file(k, "train", first, scene, step, off))
        written.append((scene, step, off))
        first += n
    w.finish({"note": "unit"})
    return w, written


def test_round_trip_values_and_manifest(tmp_path):
    w, written = _write(tmp_path / "ds")
    ds = storage.open_dataset(tmp_path / "ds", verify="eager")
    assert ds.kind == "unit" and ds.seed == 3 and len(ds) == 5
    assert ds.config["grid_shape"] == [5, 4]
    assert set(ds.versions) == {"warp", "newton", "torch", "numpy", "trimesh", "warp_sdf"}
    assert ds.versions["numpy"] == np.__version__
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    for name, entry in manifest["shards"].items():
        assert entry["sha256"] == storage.sha256_file(tmp_path / "ds" / "shards" / name)
    scenes = list(ds.scenes())
    assert [s["index"] for s in scenes] == [0, 1, 2, 3, 4]
    for k, (scene, step, off) in enumerate(written):
        for i in range(len(off) - 1):
            got = scenes[3 * k + i]
            np.testing.assert_array_equal(got["sdf"], scene["sdf"][i])
            assert got["radius"] == scene["radius"][i]
            assert got["kind"] == scene["kind"][i]
            np.testing.assert_array_equal(got["pose"], step["pose"][off[i]:off[i + 1]])
            np.testing.assert_array_equal(got["contact"], step["contact"][off[i]:off[i + 1]])
    radius = ds.array("scene.radius")
    np.testing.assert_array_equal(radius, np.concatenate([s[0]["radius"] for s in written]))


def test_corrupted_shard_is_named(tmp_path):
    _write(tmp_path / "ds")
    path = tmp_path / "ds" / "shards" / "shard-00001.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    ds = storage.open_dataset(tmp_path / "ds")  # lazy: opening is fine
    first = next(iter(ds.scenes(split="train")))
    assert first["index"] == 0
    ds.load_shard(0)
    with pytest.raises(storage.ShardError, match="shard-00001.npz.*checksum mismatch") as e:
        ds.load_shard(1)
    assert e.value.shard == "shard-00001.npz"
    with pytest.raises(storage.ShardError, match="shard-00001.npz"):
        storage.open_dataset(tmp_path / "ds", verify="eager")


def test_foreign_and_unlisted_and_missing_shards(tmp_path):
    _write(tmp_path / "a", seed=3)
    _write(tmp_path / "b", seed=4)  # another dataset (other seed -> other id)
    # a shard copied in from dataset b, with its manifest checksum patched to match: caught by its meta
    shutil.copy(tmp_path / "b" / "shards" / "shard-00000.npz", tmp_path / "a" / "shards" / "shard-00000.npz")
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    m["shards"]["shard-00000.npz"]["sha256"] = storage.sha256_file(tmp_path / "a" / "shards" / "shard-00000.npz")
    (tmp_path / "a" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(storage.ShardError, match="shard-00000.npz.*dataset_id.*foreign"):
        storage.open_dataset(tmp_path / "a").load_shard(0)
    # a file nobody listed
    shutil.copy(tmp_path / "b" / "shards" / "shard-00001.npz", tmp_path / "a" / "shards" / "shard-00007.npz")
    with pytest.raises(storage.ShardError, match="shard-00007.npz.*not listed"):
        storage.open_dataset(tmp_path / "a")
    os.unlink(tmp_path / "a" / "shards" / "shard-00007.npz")
    # a listed file that is gone
    os.unlink(tmp_path / "a" / "shards" / "shard-00001.npz")
    with pytest.raises(storage.ShardError, match="shard-00001.npz.*missing"):
        storage.open_dataset(tmp_path / "a")


def test_wrong_format_version_and_incomplete(tmp_path):
    w = storage.DatasetWriter(tmp_path / "ds", "unit", _Cfg(), 1, planned_shards=2)
    rng = np.random.default_rng(1)
    scene, step, off = _random_shard(rng, 3)
    w.record(w.write_shard_file(0, "train", 0, scene, step, off))
    with pytest.raises(storage.DatasetError, match="incomplete.*1 of 2"):
        storage.open_dataset(tmp_path / "ds")
    ds = storage.open_dataset(tmp_path / "ds", allow_partial=True)
    assert len(ds) == 3
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    m["format_version"] = 99
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(storage.DatasetError, match="format_version 99"):
        storage.open_dataset(tmp_path / "ds", allow_partial=True)


def test_writer_refuses_other_dataset_and_cleans_temporaries(tmp_path):
    _write(tmp_path / "ds", seed=3)
    with pytest.raises(storage.DatasetError, match="different kind, config or seed"):
        storage.DatasetWriter(tmp_path / "ds", "unit", _Cfg(), 4, planned_shards=2)
    # a half-written temporary left by a killed run: never read, removed on resume
    tmp = tmp_path / "ds" / "shards" / ".tmp-shard-00002.npz.abc"
    tmp.write_bytes(b"PK\x03\x04 half a zip")
    ds = storage.open_dataset(tmp_path / "ds")
    assert len(ds) == 5
    w = storage.DatasetWriter(tmp_path / "ds", "unit", _Cfg(), 3, planned_shards=2)
    assert not tmp.exists()
    assert w.pending([0, 1]) == []


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "f.bin"
    storage.atomic_write_bytes(path, b"old contents")

    def boom(src, dst):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(storage.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        storage.atomic_write_bytes(path, b"new contents that never land")
    assert path.read_bytes() == b"old contents"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]  # the temporary was removed


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="planned_shards"):
        storage.DatasetWriter(tmp_path / "x", "unit", _Cfg(), 1, planned_shards=0)
    with pytest.raises(TypeError, match="seed"):
        storage.DatasetWriter(tmp_path / "x", "unit", _Cfg(), "1", planned_shards=1)
    w = storage.DatasetWriter(tmp_path / "x", "unit", _Cfg(), 1, planned_shards=1)
    with pytest.raises(ValueError, match="leading dimension"):
        w.write_shard_file(0, "train", 0, {"a": np.zeros((3, 2)), "b": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="step_offsets"):
        w.write_shard_file(0, "train", 0, {"a": np.zeros(2)}, {"s": np.zeros(4)}, np.array([0, 3, 2]))
    with pytest.raises(storage.DatasetError, match="not a warp-sdf dataset"):
        storage.open_dataset(tmp_path)
