"""How the ops' caches churn while one push scene is planned: misses, distinct keys and the times a full cache
started again (dropping every entry), per cache and per stage (``shoot``: push.shoot_push, whose step a CUDA graph
captures with ``--cuda-graph``; ``other``).

A cache that starts again while a captured graph lives frees memory the graph's kernels address, unless the graph
keeps the entries (since 84f98e5 it does, and no cache changes during a capture); this counts how often that
happens in a planner, on the CPU (the caches' keys are shapes and values, the same on a card). 2026-12-25, one
scene each (box, seed 11): F_rigid 67 index-row and 64 constant keys, the planning F_flow 59 and 57, no cache
full (the limit is 256): so within a first scene, where the F_flow graph failed on 2026-12-24, no eviction.

Usage: python3 tools/perf/cache_churn.py [--model NAME] [--select rollout|violation] [--shoot N] [--seed S]
                                         [--index I] [--kind box|l_shape] [--json OUT]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time


def main(argv=None) -> int:
    from _planscene import Stages, add_scene_arguments, select_and_shoot

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, threads=1)
    args = ap.parse_args(argv)

    import torch

    from warp_sdf import _functionals, _inputs, _warp
    from warp_sdf.planning import pipeline, push, search
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.scenes import sample_push_scene

    torch.set_num_threads(args.threads)
    select, shoot = select_and_shoot(args)
    stage = Stages()
    misses, clears, keys = collections.Counter(), collections.Counter(), collections.defaultdict(set)
    names = {id(_inputs._INDEX_CACHE): "index rows", id(_inputs._CONSTANTS): "constants",
             id(_warp._GEO): "grid geometry"}
    keep = _warp.keep

    def counted_keep(cache, key, value, device, limit):
        name = names.get(id(cache), "other")
        misses[(name, stage.now)] += 1
        keys[name].add(key)
        if len(cache) >= limit:
            clears[(name, stage.now)] += 1
        return keep(cache, key, value, device, limit)

    _warp.keep = counted_keep
    derived = _inputs.derived

    def counted_derived(phi, kind, dims, build):
        def b():
            misses[("derived", stage.now)] += 1
            return build()
        return derived(phi, kind, dims, b)

    _inputs.derived = _functionals.derived = counted_derived  # the functionals bind it by name

    push.shoot_push = stage.wrap("shoot", push.shoot_push)
    dyn = load_model(args.model)
    cfg = pipeline.config_for(dyn, select=select, shoot_iterations=shoot)
    scene = sample_push_scene(args.seed, args.index, kind=args.kind)
    t0 = time.perf_counter()
    plan = search.plan_push(scene, dyn, cfg, device="cpu")
    wall = time.perf_counter() - t0
    caches = sorted({n for n, _ in misses} | set(keys))
    rows = [{"cache": c, "distinct_keys": len(keys[c]), "misses": misses[(c, "other")] + misses[(c, "shoot")],
             "misses_in_shoot": misses[(c, "shoot")], "restarts": clears[(c, "other")] + clears[(c, "shoot")],
             "restarts_in_shoot": clears[(c, "shoot")]} for c in caches]
    print(f"plan push, scene {args.kind} {args.seed}/{args.index}, {dyn.describe()}, select {select}, shoot {shoot}: "
          f"{wall:.0f} s, {plan.verdict}")
    print("| cache | distinct keys | misses (in shoot_push) | full cache started again (in shoot_push) |\n"
          "|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['cache']} | {r['distinct_keys']:,} | {r['misses']:,} ({r['misses_in_shoot']:,}) | "
              f"{r['restarts']:,} ({r['restarts_in_shoot']:,}) |")
    if args.json:
        from warp_sdf.sim.storage import source_revision

        with open(args.json, "w") as f:
            json.dump({"scene": {"seed": args.seed, "index": args.index, "kind": args.kind}, "model": dyn.describe(),
                       "select": select, "shoot": shoot, "verdict": plan.verdict, "wall_s": wall, "caches": rows,
                       "commit": source_revision(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())},
                      f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
