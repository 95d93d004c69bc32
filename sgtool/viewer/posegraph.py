"""Loop edges of a run's pose graph (``RUN/posegraph.json``), as line segments to draw.

The file is Open3D's own pose-graph JSON (``open3d.io.write_pose_graph``): node k is the c2w
of the run's k-th keyframe (the checkpoint's ``keyframes`` list gives its frame), edges join
two nodes, and loop edges are the ones marked ``uncertain`` (odometry edges are not drawn: they
follow the trajectory line).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgtool.errors import RunFolderError

log = logging.getLogger(__name__)

POSEGRAPH = "posegraph.json"


@dataclass
class LoopEdges:
    """E loop edges: ``segments`` [E, 2, 3] float32 world metres (source, target camera
    centres) and ``frames`` [E, 2] int64 (the source / target keyframes' frame indices, -1
    when the run's keyframe list does not match the graph)."""

    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3), np.float32))
    frames: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __len__(self) -> int:
        return int(len(self.segments))


def load_loop_edges(
    path: str | Path, est_c2w: np.ndarray | None = None, keyframes: list[int] | None = None
) -> LoopEdges:
    """The loop edges of the pose graph at ``path``.

    Endpoints are the run's estimated poses of the keyframes (``est_c2w[keyframes[node]]``,
    [T, 4, 4]) so that the edges sit on the drawn trajectory; when the keyframe list does not
    match the graph's nodes, the graph's own node poses.

    Raises:
        RunFolderError: not an Open3D pose graph, or an edge names a node it does not have.
    """
    import open3d as o3d

    path = Path(path)
    try:
        json.loads(path.read_text())  # Open3D only warns on a broken file
    except (OSError, ValueError) as exc:
        raise RunFolderError(
            f"{path}: unreadable pose graph ({exc}); re-run `sgtool slam` or delete it"
        ) from exc
    graph = o3d.io.read_pose_graph(str(path))
    nodes = len(graph.nodes)
    if nodes == 0 and len(graph.edges) == 0:
        return LoopEdges()
    node_c2w = np.stack([np.asarray(n.pose) for n in graph.nodes]) if nodes else np.zeros((0, 4, 4))
    kf = list(keyframes or [])
    use_run = est_c2w is not None and len(kf) == nodes and all(0 <= k < len(est_c2w) for k in kf)
    if est_c2w is not None and not use_run:
        log.warning(
            "%s: %d nodes but the run has %d keyframes; loop edges drawn at the graph's poses",
            path, nodes, len(kf),
        )  # fmt: skip
    centres = np.asarray(est_c2w)[kf, :3, 3] if use_run else node_c2w[:, :3, 3]
    segs, frames = [], []
    for e in graph.edges:
        if not e.uncertain:
            continue
        s, t = int(e.source_node_id), int(e.target_node_id)
        if not (0 <= s < nodes and 0 <= t < nodes):
            raise RunFolderError(
                f"{path}: an edge joins nodes {s} and {t} but the graph has {nodes} nodes; "
                "re-run `sgtool slam` or delete it"
            )
        segs.append([centres[s], centres[t]])
        frames.append([kf[s], kf[t]] if use_run else [-1, -1])
    if not segs:
        return LoopEdges()
    return LoopEdges(np.asarray(segs, np.float32), np.asarray(frames, np.int64))
