"""A Fig. 3 report (markdown and box plot) from the rows of evaluations, finished or not.

Usage: python3 scripts/fig3_report.py DIR ROWS.scenes.jsonl [ROWS.scenes.jsonl ...] [--recheck RECHECK_DIR]

``warp-sdf eval push-plan --report`` writes its report when the evaluation ends; this writes the same
report (``warp_sdf.planning.evaluate.write_report``) from whatever rows the files hold, e.g. an
evaluation on a card that was taken back before it finished. Per file: the last row of each scene
with the file's settings (rows that ran out of memory do not count: they are not results), and the
scene indices used are printed, since a part of the scenes is a sample only where it is not chosen by
what finished.

``--recheck RECHECK_DIR``: the coverages of one Newton. Each rows file ``NAME.json.scenes.jsonl`` takes its
re-executions from ``RECHECK_DIR/NAME.jsonl`` (``scripts/recheck_newton.py``): a scene's coverage is the
re-execution's; a row without one keeps its own only where its ``newton_probe`` is the reference's
(``sim.check.NEWTON_PROBE_REFERENCE``), and any other row is refused, naming the scenes, so a report never mixes
two machines' checks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _rechecked(rows: list, recheck: Path) -> tuple:
    """``rows`` with each coverage from ``recheck``'s re-execution, and the scenes that have neither a
    re-execution nor the reference's Newton (empty where all can be used)."""
    from warp_sdf.planning._runner import read_rows
    from warp_sdf.sim.check import newton_matches_reference

    again = {int(r["index"]): r for _, r in read_rows(recheck)} if recheck.exists() else {}
    out, missing = [], []
    for row in rows:
        r = again.get(int(row["index"]))
        if r is not None and abs(float(r["coverage_row"]) - float(row["coverage"])) > 1e-9:
            r = None  # the re-execution of another row of this scene (an earlier run's)
        if r is not None:
            out.append(dict(row, coverage=float(r["coverage_here"]), simulated_final_pose=r["pose_here"]))
        elif row.get("newton_probe") and newton_matches_reference(row["newton_probe"]):
            out.append(row)
        else:
            missing.append(int(row["index"]))
    return out, missing


def main(argv: list[str]) -> int:
    from warp_sdf.planning.evaluate import _model_describe, finished_rows, summarise, write_report

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the report's directory")
    ap.add_argument("rows", nargs="+", type=Path, help="eval push-plan OUT.scenes.jsonl files")
    ap.add_argument("--recheck", type=Path, default=None, metavar="DIR",
                    help="coverages re-executed by scripts/recheck_newton.py (DIR/NAME.jsonl per rows file)")
    args = ap.parse_args(argv)
    summaries, rows_of = [], []
    for path in args.rows:
        settings, done = finished_rows(path)  # the newest spelling of the settings; earlier ones count too
        if settings is None:
            print(f"{path}: no rows", file=sys.stderr)
            return 1
        if not done:
            print(f"{path}: no finished scene (every row a resource failure)", file=sys.stderr)
            return 1
        rows = [done[i] for i in sorted(done)]
        if args.recheck is not None:
            name = path.name.removesuffix(".scenes.jsonl").removesuffix(".json")
            rows, missing = _rechecked(rows, args.recheck / f"{name}.jsonl")
            if missing:
                print(f"{path}: scenes {missing} were checked in another Newton and have no re-execution in "
                      f"{args.recheck / (name + '.jsonl')} (scripts/recheck_newton.py --rows {path} --out ...)",
                      file=sys.stderr)
                return 1
        s = summarise(rows, settings, _model_describe(settings["model"]))
        summaries.append(s)
        rows_of.append(rows)
        print(f"{path.name}: {len(rows)} scenes {sorted(done)}, median {100 * s['coverage_median']:.1f} %, "
              f"mean {100 * s['coverage_mean']:.1f} %")
    note = "" if args.recheck is None else (
        f"Every coverage is one Newton's: the reference's (`sim.check.NEWTON_PROBE_REFERENCE`), the rows' own check "
        f"where their `newton_probe` is the reference's, else their re-execution in `{args.recheck}`.")
    print(f"wrote {write_report(summaries, rows_of, args.out, note=note)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
