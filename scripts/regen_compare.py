"""Regenerate shards of a stored dataset with the current code and compare them array by array.

Usage: python3 scripts/regen_compare.py DATASET_DIR SHARD [SHARD ...]

Each named shard (index) is generated again from the dataset's own kind, resolved
config and seed (``generate_push_shard`` / ``generate_hang_shard``) and compared with
the stored arrays: exit status 0 when every array is identical (NaN equal to NaN),
1 otherwise, with the differing array names printed. Use it to check that a code
change left a dataset valid (the simulation is deterministic for a given seed).
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(argv: list[str]) -> int:
    from warp_sdf.sim import datagen
    from warp_sdf.sim.storage import open_dataset

    if len(argv) < 2:
        print(__doc__)
        return 2
    ds = open_dataset(argv[0])
    kind = ds.kind
    config = datagen._config_from_dict(kind, ds.config)
    seed = int(ds.seed)
    tasks = datagen.plan_shards(config)
    gen = datagen.generate_push_shard if kind == "push" else datagen.generate_hang_shard
    ok = True
    for index in (int(a) for a in argv[1:]):
        t0 = time.perf_counter()
        new = gen(config, seed, tasks[index])
        flat = {f"{g}.{n}": v for g, d in new.items() if isinstance(d, dict) for n, v in d.items()}
        flat.update({n: v for n, v in new.items() if not isinstance(v, dict)})
        old = ds.load_shard(index)
        diff, missing = [], []
        for name, a in old.items():
            if name not in flat:
                missing.append(name)
                continue
            a, b = np.asarray(a), np.asarray(flat[name])
            same = a.shape == b.shape and (np.array_equal(a, b, equal_nan=True) if a.dtype.kind == "f"
                                           else np.array_equal(a, b))
            if not same:
                diff.append(name)
        extra = sorted(set(flat) - set(old))
        good = not diff and not missing and not extra
        ok &= good
        print(f"shard {index}: {'identical' if good else 'DIFFERENT'} ({len(old)} arrays, "
              f"{time.perf_counter() - t0:.1f} s)" + (f"; differ: {diff}" if diff else "")
              + (f"; not regenerated: {missing}" if missing else "") + (f"; new: {extra}" if extra else ""))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
