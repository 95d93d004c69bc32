"""The loop-closure figure of docs/slam.md: a trajectory before / after correction, top view.

    python scripts/loop_figure.py BEFORE_RUN AFTER_RUN OUT.png [--title TEXT]

BEFORE_RUN and AFTER_RUN are two runs of one sequence (e.g. ``--set loop.enabled=false`` and
the default); the ground truth is AFTER_RUN's ``trajectory_gt.txt``, and AFTER_RUN's
``posegraph.json`` (when present) gives the loop edges drawn between the corrected keyframes.
Prints the two ATE RMSE values (cm) as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sgtool.errors import RunFolderError, SgtoolError
from sgtool.eval.ranges import run_trajectories
from sgtool.slam.plots import plot_loop_correction


def loop_pairs(run_dir: Path, est_c2w: np.ndarray) -> np.ndarray | None:
    """[E, 2] frame indices of RUN/posegraph.json's loop edges, None without the file."""
    path = run_dir / "posegraph.json"
    if not path.is_file():
        return None
    from sgtool.run_folder import load_run
    from sgtool.viewer.posegraph import load_loop_edges

    edges = load_loop_edges(path, est_c2w, load_run(run_dir).keyframes)
    return edges.frames if (edges.frames >= 0).all() else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("before", type=Path, help="run folder without loop correction")
    ap.add_argument("after", type=Path, help="run folder with loop correction")
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("--title", default="loop closure, top view")
    args = ap.parse_args(argv)
    try:
        idx_b, before, _ = run_trajectories(args.before)
        idx_a, after, gt = run_trajectories(args.after)
        if not np.array_equal(idx_a, idx_b):
            raise RunFolderError(
                f"{args.before} and {args.after} hold different frames ({len(idx_b)} vs "
                f"{len(idx_a)}); compare two runs of the same sequence and frames"
            )
        ate = plot_loop_correction(
            args.out, gt, before, after, loop_pairs(args.after, after), title=args.title
        )
    except SgtoolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(args.out), **ate}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
