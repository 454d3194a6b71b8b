"""Dataset storage: round trip, atomic writes, resume bookkeeping, corrupted/foreign shard detection."""

from __future__ import annotations

import json
import math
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


# ---------------------------------------------------------------------------- sample indices


PUSH_LO, PUSH_HI = (-0.35, -0.35), (0.35, 0.35)


def _push_like(root, n_shards=6, per_shard=3, seed=0, grid=(6, 5)):
    """A push-format dataset of random episodes; some poses put the object or pusher off the grid."""
    rng = np.random.default_rng(seed)
    cfg = {"name": "unit", "grid_lo": list(PUSH_LO), "grid_hi": list(PUSH_HI), "grid_shape": list(grid)}
    w = storage.DatasetWriter(root, "push", cfg, seed, planned_shards=n_shards)
    for k in range(n_shards):
        n = per_shard
        pushes = rng.integers(1, 4, n)
        push_index, lengths = [], []
        for i in range(n):
            lens = rng.integers(1, 9, pushes[i])  # a push of one row yields no pair
            push_index.append(np.repeat(np.arange(pushes[i]), lens))
            lengths.append(lens.sum())
        off = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        rows = int(off[-1])
        half = rng.uniform(0.02, 0.06, (n, 2))
        foot = np.full((n, 8, 2), np.nan, np.float32)
        foot[:, :4] = np.stack([half * [-1, -1], half * [1, -1], half * [1, 1], half * [-1, 1]], axis=1)
        scene = {"footprint": foot, "footprint_count": np.full(n, 4, np.int32),
                 "pusher_radius": rng.uniform(0.01, 0.025, n).astype(np.float32),
                 "sdf_object": rng.standard_normal((n, *grid)).astype(np.float32),
                 "sdf_pusher": rng.standard_normal((n, *grid)).astype(np.float32)}
        step = {"object_pose": np.column_stack([rng.uniform(-0.32, 0.32, (rows, 2)),
                                                rng.uniform(-3, 3, rows)]).astype(np.float32),
                "pusher_xy": rng.uniform(-0.34, 0.34, (rows, 2)).astype(np.float32),
                "contact": rng.random(rows) < 0.5, "push_index": np.concatenate(push_index).astype(np.int16)}
        w.record(w.write_shard_file(k, "train", k * per_shard, scene, step, off))
    w.finish()
    return root


def _inside(scene, row):
    """Independent check: posed box corners and the pusher disc within the grid box."""
    q = scene["object_pose"][row].astype(np.float64)
    c, s = math.cos(q[2]), math.sin(q[2])
    corners = scene["footprint"][: scene["footprint_count"]].astype(np.float64) @ np.array([[c, s], [-s, c]]) + q[:2]
    obj = bool(np.all(corners >= PUSH_LO) and np.all(corners <= PUSH_HI))
    p, r = scene["pusher_xy"][row].astype(np.float64), float(scene["pusher_radius"])
    pus = bool(np.all(p - r >= PUSH_LO) and np.all(p + r <= PUSH_HI))
    return obj, pus


def _reference_pairs(ds, history):
    """Samples by a plain loop over ds.scenes(): (scene id, row t) in order, and skip counts."""
    out, skipped = [], {"object_outside_grid": 0, "pusher_outside_grid": 0}
    for sid, scene in enumerate(ds.scenes()):
        k = scene["push_index"]
        for t in range(history, len(k)):
            if not np.all(k[t - history: t + 1] == k[t]):
                continue
            ins = [_inside(scene, r) for r in range(t - history, t + 1)]
            if not all(o for o, _ in ins):
                skipped["object_outside_grid"] += 1
            elif not all(p for _, p in ins):
                skipped["pusher_outside_grid"] += 1
            else:
                out.append((sid, t))
    return out, skipped


@pytest.mark.parametrize("history", [1, 2])
def test_push_pairs_equal_sequential_reading(tmp_path, history):
    root = _push_like(tmp_path / "ds")
    ds = storage.open_dataset(root)
    pairs = ds.push_pairs(history=history)
    ref, skipped = _reference_pairs(storage.open_dataset(root), history)
    assert pairs.skipped == skipped and skipped["object_outside_grid"] > 0 and skipped["pusher_outside_grid"] > 0
    assert len(pairs) == len(ref) > 15
    assert pairs.candidates == len(ref) + sum(skipped.values())
    np.testing.assert_array_equal(pairs.scene_of, [s for s, _ in ref])
    scenes = list(storage.open_dataset(root).scenes())
    perm = np.random.default_rng(1).permutation(len(pairs))
    b = pairs.read(perm)
    for j, i in enumerate(perm):
        sid, t = ref[i]
        sc = scenes[sid]
        assert b["scene"][j] == sid and b["row"][j] == t
        np.testing.assert_array_equal(b["object_pose"][j], sc["object_pose"][t - history: t + 1])
        np.testing.assert_array_equal(b["pusher_xy"][j], sc["pusher_xy"][t - history: t + 1])
        assert b["contact"][j] == sc["contact"][t]
        np.testing.assert_array_equal(b["sdf_object"][j], sc["sdf_object"])
        np.testing.assert_array_equal(b["sdf_pusher"][j], sc["sdf_pusher"])
        np.testing.assert_array_equal(b["footprint"][j], sc["footprint"])
        assert b["footprint_count"][j] == sc["footprint_count"] and b["pusher_radius"][j] == sc["pusher_radius"]
        # never across a push, never a push's first row as step t
        rows = sc["push_index"][t - history: t + 1]
        assert np.all(rows == rows[0]) and t - history >= 0
    assert b["object_pose"].shape == (len(perm), history + 1, 3) and b["object_pose"].dtype == np.float32
    one = pairs[int(perm[0])]
    assert one["object_pose"].shape == (history + 1, 3)
    np.testing.assert_array_equal(one["sdf_object"], b["sdf_object"][0])
    # a subset is a view on the same samples
    sub = pairs.subset(perm[:5])
    assert len(sub) == 5
    np.testing.assert_array_equal(sub.read(np.arange(5))["object_pose"], b["object_pose"][:5])
    np.testing.assert_array_equal(sub.scene_of, pairs.scene_of[perm[:5]])
    with pytest.raises(IndexError):
        pairs.read([len(pairs)])


def test_shuffled_reads_decode_each_shard_a_bounded_number_of_times(tmp_path):
    root = _push_like(tmp_path / "ds", n_shards=12, per_shard=3, grid=(40, 40))
    one_shard = 2 * 3 * 40 * 40 * 4  # the SDF bytes of one shard
    big = storage.open_dataset(root)
    pairs = big.push_pairs()
    n = len(pairs)
    perm = np.random.default_rng(0).permutation(n)
    for start in range(0, n, 16):  # shuffled batches, a cache that holds everything
        pairs.read(perm[start:start + 16])
    # one decode for the index (poses), one for the SDFs on first use, never again
    assert set(big.load_counts.values()) == {2}
    # a cache a bit larger than two shards: block-shuffled order decodes each shard once per pass
    small = storage.open_dataset(root, cache_bytes=3 * one_shard)
    pairs = small.push_pairs()
    base = dict(small.load_counts)
    order = pairs.shard_block_permutation(3, shards_per_block=2)
    assert sorted(order.tolist()) == list(range(n))
    for start in range(0, n, 16):
        pairs.read(order[start:start + 16])
    extra = {k: v - base[k] for k, v in small.load_counts.items()}
    assert max(extra.values()) == 1
    # one batch that touches every shard, in shuffled order: each shard is fetched once for it
    tiny = storage.open_dataset(root, cache_bytes=0)
    pairs = tiny.push_pairs()
    base = dict(tiny.load_counts)
    pairs.read(perm)
    assert all(v - base[k] == 1 for k, v in tiny.load_counts.items())
    # whereas a fully shuffled order through that small cache does thrash (what the block order avoids)
    before = sum(small.load_counts.values())
    pp = small.push_pairs()
    for start in range(0, n, 4):
        pp.read(perm[start:start + 4])
    assert sum(small.load_counts.values()) - before > 2 * len(small.shards)


def test_sample_indices_pickle_without_cache_and_reopen(tmp_path):
    import pickle

    root = _push_like(tmp_path / "ds")
    ds = storage.open_dataset(root)
    pairs = ds.push_pairs()
    want = pairs.read(np.arange(len(pairs))[::-1])
    blob = pickle.dumps(pairs)
    assert len(blob) < 20_000  # index arrays only: no decoded arrays travel
    back = pickle.loads(blob)
    assert back.dataset.load_counts == {} and len(back.dataset._cache) == 0
    got = back.read(np.arange(len(pairs))[::-1])
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])


def test_push_pairs_through_dataloader_workers(tmp_path):
    torch = pytest.importorskip("torch")
    from torch.utils.data import BatchSampler, DataLoader, SequentialSampler

    root = _push_like(tmp_path / "ds")
    pairs = storage.open_dataset(root).push_pairs()
    batches = BatchSampler(SequentialSampler(range(len(pairs))), batch_size=8, drop_last=False)
    loader = DataLoader(pairs, sampler=batches, batch_size=None, num_workers=2,
                        multiprocessing_context="spawn")
    got = torch.cat([b["object_pose"] for b in loader])
    np.testing.assert_array_equal(got.numpy(), pairs.read(np.arange(len(pairs)))["object_pose"])


def test_hang_samples_equal_sequential_reading(tmp_path):
    rng = np.random.default_rng(2)
    w = storage.DatasetWriter(tmp_path / "h", "hang", {"name": "unit", "grid_shape": [4, 4, 4]}, 0, planned_shards=3)
    first = {"train": 0, "test": 0}
    for k, split in enumerate(["train", "test", "train"]):
        n, p = 2, 5
        scene = {"mug_pose": rng.standard_normal((n, p, 7)).astype(np.float32), "success": rng.random((n, p)) < 0.3,
                 "collision_free": rng.random((n, p)) < 0.8, "by_handle": rng.random((n, p)) < 0.2,
                 "grid_lo": rng.standard_normal((n, 3)).astype(np.float32),
                 "grid_hi": rng.standard_normal((n, 3)).astype(np.float32),
                 "sdf_mug": rng.standard_normal((n, 4, 4, 4)).astype(np.float32),
                 "sdf_hook": rng.standard_normal((n, 4, 4, 4)).astype(np.float32)}
        w.record(w.write_shard_file(k, split, first[split], scene))
        first[split] += n
    w.finish()
    ds = storage.open_dataset(tmp_path / "h")
    ref = []
    for sid, sc in enumerate(ds.scenes()):
        for j in range(5):
            ref.append((sid, sc["split"], j, sc))
    for split in ("train", "test"):
        hs = ds.hang_samples(split=split)
        want = [r for r in ref if r[1] == split]
        assert len(hs) == len(want) == (20 if split == "train" else 10) and hs.has_by_handle
        np.testing.assert_array_equal(hs.scene_of, [r[0] for r in want])
        perm = np.random.default_rng(3).permutation(len(hs))
        b = hs.read(perm)
        for j, i in enumerate(perm):
            sid, _, pose, sc = want[i]
            assert b["scene"][j] == sid and b["pose_index"][j] == pose
            for key in ("mug_pose", "success", "collision_free", "by_handle"):
                np.testing.assert_array_equal(b[key][j], sc[key][pose])
            for key in ("sdf_mug", "sdf_hook", "grid_lo", "grid_hi"):
                np.testing.assert_array_equal(b[key][j], sc[key])
    assert len(ds.hang_samples(split=None)) == 30
    with pytest.raises(storage.DatasetError, match="push pairs need a push dataset"):
        ds.push_pairs()
    with pytest.raises(storage.DatasetError, match="hang samples need a hang dataset"):
        storage.open_dataset(_push_like(tmp_path / "p")).hang_samples()


# ---------------------------------------------------------------------------- what a user meets


def test_files_are_written_with_the_umask_mode(tmp_path):
    old = os.umask(0o022)
    try:
        _write(tmp_path / "a")
        os.umask(0o077)
        _write(tmp_path / "b")
    finally:
        os.umask(old)
    for root, mode in ((tmp_path / "a", 0o644), (tmp_path / "b", 0o600)):
        files = [root / "manifest.json", *sorted((root / "shards").iterdir())]
        assert len(files) == 3
        assert {f.stat().st_mode & 0o777 for f in files} == {mode}


def test_other_dataset_message_names_the_fields_and_out_under_a_file(tmp_path):
    from warp_sdf.errors import UsageError, WarpSdfError

    _write(tmp_path / "ds", seed=3)
    with pytest.raises(storage.DatasetConflictError, match=r"seed: 3 != 4") as e:
        storage.DatasetWriter(tmp_path / "ds", "unit", _Cfg(), 4, planned_shards=2)
    assert "config." not in str(e.value) and "kind:" not in str(e.value)  # only the seed differs
    with pytest.raises(storage.DatasetConflictError, match=r"config\.scenes_per_shard: 3 != 4") as e:
        storage.DatasetWriter(tmp_path / "ds", "unit", _Cfg(scenes_per_shard=4), 3, planned_shards=2)
    assert "seed:" not in str(e.value) and "kind:" not in str(e.value)
    assert isinstance(e.value, UsageError) and isinstance(e.value, storage.DatasetError)
    (tmp_path / "file").write_text("x")
    with pytest.raises(storage.DatasetConflictError, match="is a file, not a directory") as e:
        storage.DatasetWriter(tmp_path / "file" / "ds", "unit", _Cfg(), 1, planned_shards=1)
    assert str(tmp_path / "file") in str(e.value)
    assert isinstance(e.value, WarpSdfError)


def test_json_outputs_are_strict(tmp_path):
    from warp_sdf.errors import UsageError

    obj = {"a": float("nan"), "b": [1.0, float("inf"), np.float32("nan")], "c": np.array([np.nan, 2.0]),
           "d": (np.int64(3),), "e": "NaN"}
    text = storage.dumps_json(obj)
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON")) == {
        "a": None, "b": [1.0, None, None], "c": [None, 2.0], "d": [3], "e": "NaN"}
    storage.write_json(tmp_path / "out.json", obj)
    assert (tmp_path / "out.json").read_text() == text
    (tmp_path / "f").write_text("")
    with pytest.raises(UsageError, match="cannot write"):
        storage.write_json(tmp_path / "f" / "out.json", obj)


def test_written_shard_is_staged_until_recorded_and_a_signal_waits_for_the_commit(tmp_path):
    """A finished but unrecorded shard (the worker wrote it, the parent was stopped before listing it)
    is invisible to readers and removed on resume; SIGTERM during ``record`` is raised after the commit."""
    import signal

    from warp_sdf._signals import sigterm_as_interrupt

    root = tmp_path / "ds"
    w = storage.DatasetWriter(root, "unit", _Cfg(), 1, planned_shards=2)
    rng = np.random.default_rng(2)
    scene, step, off = _random_shard(rng, 3)
    entry = w.write_shard_file(0, "train", 0, scene, step, off)
    assert not (root / "shards" / "shard-00000.npz").exists()
    assert len(storage.open_dataset(root, allow_partial=True)) == 0  # the staged file is not a shard
    storage.DatasetWriter(root, "unit", _Cfg(), 1, planned_shards=2)  # a resumed run drops it
    assert not any((root / "shards").iterdir())

    entry = w.write_shard_file(0, "train", 0, scene, step, off)
    real = w._write_manifest

    def signalled_write():  # SIGTERM arrives between the move and the manifest write
        os.kill(os.getpid(), signal.SIGTERM)
        real()

    w._write_manifest = signalled_write
    with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
        w.record(entry)
    ds = storage.open_dataset(root, allow_partial=True, verify="eager")
    assert len(ds) == 3 and [s.name for s in ds.shards] == ["shard-00000.npz"]
