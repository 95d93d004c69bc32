"""ATE of frame ranges of sgtool runs (loop-closure benchmarks: first lap vs second lap).

    python scripts/ate_ranges.py RUN [RUN ...] [--range 0:300 --range 300:600] [--json]

A range is START:END, frames START..END-1 (``:`` alone = all frames). Two numbers per range
(docs/slam.md, "Loop closure: test scenes"; sgtool/eval/ranges.py): ``aligned``, the run
aligned once rigidly on all its frames (as ``ate_rmse_cm``), and ``raw``, not aligned (runs
anchored at the ground-truth first pose: the error grows with the drift). Prints one line per
run and range, or with --json one object per run: {"run", "aligned": [{start, end, frames,
rmse_cm, mean_cm, max_cm}], "raw": [...]}.
"""

from __future__ import annotations

import argparse
import json
import sys

from sgtool.errors import SgtoolError
from sgtool.eval.ranges import ate_over_ranges, parse_range, run_trajectories


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run folders (`sgtool slam --out`)")
    ap.add_argument("--range", dest="ranges", action="append", default=None,
                    help="START:END (repeatable; default 0:300, 300:600 and all)")  # fmt: skip
    ap.add_argument("--json", action="store_true", help="print JSON lines")
    args = ap.parse_args(argv)
    try:
        ranges = [parse_range(r) for r in (args.ranges or ["0:300", "300:600", ":"])]
        for run in args.runs:
            idx, est, gt = run_trajectories(run)
            rows = {a: ate_over_ranges(est, gt, ranges, idx, align=a) for a in ("all", "none")}
            if args.json:
                print(json.dumps({"run": run, "aligned": rows["all"], "raw": rows["none"]}))
                continue
            for r, raw in zip(rows["all"], rows["none"], strict=True):
                frames = f"frames {r['start']}-{r['end'] - 1} ({r['frames']})"
                stats = f"{r['rmse_cm']:.3f} cm (max {r['max_cm']:.3f})"
                raw_stats = f"{raw['rmse_cm']:.3f} cm (max {raw['max_cm']:.3f})"
                print(f"{run}  {frames}: ATE RMSE aligned {stats}, raw {raw_stats}")
    except SgtoolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
