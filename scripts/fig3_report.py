"""A Fig. 3 report (markdown and box plot) from the rows of evaluations, finished or not.

Usage: python3 scripts/fig3_report.py DIR ROWS.scenes.jsonl [ROWS.scenes.jsonl ...]

``warp-sdf eval push-plan --report`` writes its report when the evaluation ends; this writes the same
report (``warp_sdf.planning.evaluate.write_report``) from whatever rows the files hold, e.g. an
evaluation on a card that was taken back before it finished. Per file: the last row of each scene
with the file's settings (rows that ran out of memory do not count: they are not results), and the
scene indices used are printed, since a part of the scenes is a sample only where it is not chosen by
what finished.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    from warp_sdf.planning.evaluate import _model_describe, finished_rows, summarise, write_report

    if len(argv) < 2:
        print(__doc__)
        return 2
    out = Path(argv[0])
    summaries, rows_of = [], []
    for name in argv[1:]:
        path = Path(name)
        settings, done = finished_rows(path)  # the newest spelling of the settings; earlier ones count too
        if settings is None:
            print(f"{path}: no rows", file=sys.stderr)
            return 1
        if not done:
            print(f"{path}: no finished scene (every row a resource failure)", file=sys.stderr)
            return 1
        rows = [done[i] for i in sorted(done)]
        s = summarise(rows, settings, _model_describe(settings["model"]))
        summaries.append(s)
        rows_of.append(rows)
        print(f"{path.name}: {len(rows)} scenes {sorted(done)}, median {100 * s['coverage_median']:.1f} %, "
              f"mean {100 * s['coverage_mean']:.1f} %")
    print(f"wrote {write_report(summaries, rows_of, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
