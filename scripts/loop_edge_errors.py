"""How far the accepted loop edges of sgtool runs are from the ground truth (false accepts).

    PYTHONPATH=$PWD python scripts/loop_edge_errors.py RUN [RUN ...] [--json]

Reads RUN/posegraph.json (nodes = keyframes in keyframe order, loop edges = the ``uncertain``
ones the graph kept), RUN/frames.jsonl (which frames are keyframes) and the ground truth of
RUN/trajectory_gt.txt; for every loop edge, the error of its relative pose against the true
relative pose of its two keyframes. A false accept is off by more than 5 cm or 5 degrees
(scripts/loop_bench.py's rule). Prints one line per run (or one JSON object with --json).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FALSE_M, FALSE_DEG = 0.05, 5.0


def edge_errors(run: str | Path) -> list[dict]:
    """[{source, target, error_cm, error_deg}] for each loop edge of ``run``'s pose graph
    (source / target: processed-frame indices of the keyframes)."""
    import open3d as o3d

    from sgtool.errors import RunFolderError
    from sgtool.eval.ranges import run_trajectories

    run = Path(run)
    for name in ("frames.jsonl", "posegraph.json"):
        if not (run / name).is_file():
            raise RunFolderError(f"{run / name}: missing; run `sgtool slam` with loop.enabled=true")
    frames = [json.loads(x) for x in (run / "frames.jsonl").read_text().splitlines() if x.strip()]
    keyframes = [f["index"] for f in frames if f.get("keyframe")]
    pg = o3d.io.read_pose_graph(str(run / "posegraph.json"))
    if len(pg.nodes) != len(keyframes):
        raise RunFolderError(
            f"{run / 'posegraph.json'}: {len(pg.nodes)} nodes but frames.jsonl has "
            f"{len(keyframes)} keyframes; the two files are not of one run"
        )
    idx, _, gt = run_trajectories(run)
    gt_of = {int(i): g for i, g in zip(idx, gt, strict=True)}
    out = []
    for e in pg.edges:
        if not e.uncertain:
            continue
        s, t = keyframes[e.source_node_id], keyframes[e.target_node_id]
        if s not in gt_of or t not in gt_of:
            continue
        truth = np.linalg.inv(gt_of[t]) @ gt_of[s]
        d = np.linalg.inv(truth) @ np.asarray(e.transformation)
        cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)
        out.append(
            {
                "source": s,
                "target": t,
                "error_cm": float(np.linalg.norm(d[:3, 3]) * 100),
                "error_deg": float(np.degrees(np.arccos(cos))),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from sgtool.errors import SgtoolError

    for run in args.runs:
        try:
            rows = edge_errors(run)
        except SgtoolError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        cm = np.array([r["error_cm"] for r in rows]) if rows else np.zeros(0)
        deg = np.array([r["error_deg"] for r in rows]) if rows else np.zeros(0)
        false = int(((cm > FALSE_M * 100) | (deg > FALSE_DEG)).sum())
        summary = {
            "run": run,
            "loop_edges": len(rows),
            "false_accepts": false,
            "median_error_cm": float(np.median(cm)) if len(cm) else None,
            "max_error_cm": float(cm.max()) if len(cm) else None,
            "max_error_deg": float(deg.max()) if len(deg) else None,
        }
        if args.json:
            print(json.dumps(summary))
        else:
            print(
                f"{run}: {summary['loop_edges']} loop edges, {false} false (> 5 cm / 5 deg)"
                + (
                    f", error median {summary['median_error_cm']:.2f} cm, max "
                    f"{summary['max_error_cm']:.2f} cm / {summary['max_error_deg']:.2f} deg"
                    if len(cm)
                    else ""
                )
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
