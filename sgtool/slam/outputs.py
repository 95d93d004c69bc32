"""Writing the run folder (contract in sgtool/run_folder.py and docs/outputs.md)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from sgtool.run_folder import atomic_write_text, json_safe, write_json, write_tum_trajectory

log = logging.getLogger(__name__)


def write_config(run_dir: Path, pipeline) -> None:
    atomic_write_text(Path(run_dir) / "config.toml", pipeline.cfg.to_toml())


def write_trajectories(run_dir: Path, pipeline) -> None:
    run_dir = Path(run_dir)
    write_tum_trajectory(run_dir / "trajectory.txt", pipeline.timestamps, pipeline.estimated_c2w())
    idx = [i for i, g in enumerate(pipeline.gt_poses) if g is not None]
    if idx:
        write_tum_trajectory(
            run_dir / "trajectory_gt.txt",
            [pipeline.timestamps[i] for i in idx],
            np.stack([pipeline.gt_poses[i] for i in idx]),
        )


def write_frames(run_dir: Path, pipeline) -> None:
    """``frames.jsonl``: one JSON object per processed frame (the pipeline's FrameStats:
    tracking loss, start, failure / recovery and its reason, mapping, Gaussian counts)."""
    lines = [json.dumps(json_safe(vars(s))) for s in pipeline.stats]
    atomic_write_text(Path(run_dir) / "frames.jsonl", "\n".join(lines) + ("\n" if lines else ""))


def write_loop_outputs(run_dir: Path, pipeline) -> None:
    """With loop closure: ``posegraph.json`` (Open3D's pose-graph JSON: keyframe c2w nodes,
    odometry edges, unpruned loop edges marked ``uncertain``) and ``loops.jsonl`` (one
    line per tested candidate, see docs/outputs.md)."""
    loop = getattr(pipeline, "loop", None)
    if loop is None:
        return
    from sgtool.slam.loop.graph import write_pose_graph

    run_dir = Path(run_dir)
    poses = {k: pipeline.poses[k] for k in loop.graph.ids}
    write_pose_graph(run_dir / "posegraph.json", loop.graph, poses)
    lines = [json.dumps(json_safe(r)) for r in loop.rows]
    atomic_write_text(run_dir / "loops.jsonl", "\n".join(lines) + ("\n" if lines else ""))


def write_outputs(run_dir: Path, pipeline, metrics: dict[str, Any]) -> dict[str, Any]:
    """config.toml, trajectory*.txt, metrics.json, frames.jsonl, with loop closure
    posegraph.json and loops.jsonl, and plots/*.png; returns the public metrics."""
    run_dir = Path(run_dir)
    write_config(run_dir, pipeline)
    write_trajectories(run_dir, pipeline)
    public = json_safe({k: v for k, v in metrics.items() if not k.startswith("_")})
    write_json(run_dir / "metrics.json", public)
    write_frames(run_dir, pipeline)
    write_loop_outputs(run_dir, pipeline)
    try:
        from sgtool.slam.plots import write_plots

        write_plots(run_dir / "plots", pipeline, metrics)
    except Exception as exc:  # noqa: BLE001 - plots are a convenience, never fatal
        log.warning("could not write plots: %s", exc)
    return public
