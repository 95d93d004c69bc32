"""The keyframe pose graph of loop closure and its solve (Open3D ``global_optimization``).

Nodes are keyframes (processed-frame indices, in keyframe order) at the pose the map
currently believes (``c2w``, float64 [4, 4]). Edges:

- odometry: between consecutive keyframes, the relative pose of the current trajectory
  (``inv(c2w_b) @ c2w_a``, so without loops the solve keeps every pose) with the
  information matrix of the registration that measured it (:meth:`KeyframeGraph.add_keyframe`);
- loop: a verified registration ``T_target_source`` (``x_target = T @ x_source``) between a
  new keyframe and an old one, marked ``uncertain`` so that the line process may prune it.

Open3D's convention matches ours: a node's ``pose`` is its c2w, an edge's ``transformation``
maps source-camera points into the target camera, and its residual vanishes when
``inv(pose_target) @ pose_source == transformation``. Information matrices are 6 x 6 in
Open3D's order (rotation, then translation).

A loop edge the solve prunes (line-process weight below ``edge_prune_threshold``) is
marked ``pruned`` and never used again: a graph whose only loops were pruned solves to the
poses it started from.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["GraphSolution", "KeyframeGraph", "LoopEdge", "write_pose_graph"]


@dataclass
class LoopEdge:
    """A verified loop constraint between two keyframes."""

    source: int  # keyframe id (processed-frame index) of the newer keyframe
    target: int  # keyframe id of the older keyframe
    T_target_source: np.ndarray  # [4, 4] float64: x_target_cam = T @ x_source_cam
    information: np.ndarray  # [6, 6] float64
    pruned: bool = False  # the line process rejected it (it no longer constrains the graph)
    weight: float = 1.0  # line-process weight of the last solve (1 = fully trusted)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": int(self.source),
            "target": int(self.target),
            "T_target_source": np.asarray(self.T_target_source, dtype=np.float64).copy(),
            "information": np.asarray(self.information, dtype=np.float64).copy(),
            "pruned": bool(self.pruned),
            "weight": float(self.weight),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LoopEdge:
        return cls(
            int(d["source"]), int(d["target"]),
            np.asarray(d["T_target_source"], dtype=np.float64).copy(),
            np.asarray(d["information"], dtype=np.float64).copy(),
            bool(d.get("pruned", False)), float(d.get("weight", 1.0)),
        )  # fmt: skip


@dataclass
class GraphSolution:
    """What one solve returned."""

    c2w: dict[int, np.ndarray]  # keyframe id -> [4, 4] float64 solved pose
    pruned: list[LoopEdge] = field(default_factory=list)  # loops pruned by this solve
    kept: list[LoopEdge] = field(default_factory=list)  # loops that constrain the solution


class KeyframeGraph:
    """Keyframe nodes, odometry information between consecutive ones, loop edges.

    Poses are not stored: every solve takes the trajectory's current keyframe poses (after
    bundle adjustment or an earlier loop moved them), so odometry edges always describe the
    map's latest belief and a graph without loops solves to exactly those poses.
    """

    def __init__(self) -> None:
        self.ids: list[int] = []  # keyframe ids in keyframe order
        self.odometry_information: list[np.ndarray] = []  # [6, 6] for ids[k] -> ids[k + 1]
        self.loops: list[LoopEdge] = []

    def __len__(self) -> int:
        return len(self.ids)

    def add_keyframe(self, kf_id: int, information: np.ndarray | None = None) -> None:
        """Append keyframe ``kf_id``; ``information`` [6, 6] is that of the odometry edge
        from the previous keyframe (ignored for the first; identity when None)."""
        if self.ids and kf_id <= self.ids[-1]:
            raise ValueError(f"keyframe {kf_id} is not after keyframe {self.ids[-1]}")
        if self.ids:
            info = np.eye(6) if information is None else np.asarray(information, np.float64)
            self.odometry_information.append(info.copy())
        self.ids.append(int(kf_id))

    def add_loop(self, edge: LoopEdge) -> None:
        for k in (edge.source, edge.target):
            if k not in self.ids:
                raise ValueError(f"loop edge names keyframe {k}, which is not in the graph")
        self.loops.append(edge)

    @property
    def active_loops(self) -> list[LoopEdge]:
        return [e for e in self.loops if not e.pruned]

    def pose_graph(self, c2w: dict[int, np.ndarray], loops: list[LoopEdge] | None = None):
        """The ``open3d.pipelines.registration.PoseGraph``: nodes at ``c2w`` (keyframe id ->
        [4, 4]), odometry edges from those poses, then ``loops`` (default: the active ones)
        as uncertain edges."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        pg = reg.PoseGraph()
        index = {k: n for n, k in enumerate(self.ids)}
        for k in self.ids:
            pg.nodes.append(reg.PoseGraphNode(np.asarray(c2w[k], dtype=np.float64)))
        for n, info in enumerate(self.odometry_information):
            a, b = self.ids[n], self.ids[n + 1]
            rel = np.linalg.inv(c2w[b]) @ c2w[a]
            pg.edges.append(reg.PoseGraphEdge(n, n + 1, rel, info, uncertain=False))
        for e in self.active_loops if loops is None else loops:
            pg.edges.append(
                reg.PoseGraphEdge(
                    index[e.source],
                    index[e.target],
                    e.T_target_source,
                    e.information,
                    uncertain=True,
                )  # fmt: skip
            )
        return pg

    def optimise(
        self,
        c2w: dict[int, np.ndarray],
        *,
        max_correspondence_distance: float = 0.05,
        edge_prune_threshold: float = 0.25,
        preference_loop_closure: float = 1.0,
        reference_node: int = 0,
        max_iterations: int = 100,
    ) -> GraphSolution:
        """Solve the graph from the poses ``c2w`` (keyframe id -> [4, 4] c2w, every node):
        Levenberg-Marquardt with Open3D's line process over the loop edges.

        Args:
            max_correspondence_distance: metres; scales the line process (Open3D's option).
            edge_prune_threshold: loops whose line-process weight ends below this are pruned.
            preference_loop_closure: weight of loop edges against odometry edges.
            reference_node: the node (index in keyframe order) held fixed.
            max_iterations: LM iterations.

        Returns:
            the solved poses of every node; the loop edges pruned by this solve are marked
            ``pruned`` in the graph. Without an active loop, the input poses unchanged.
        """
        import open3d as o3d

        loops = self.active_loops
        out = {k: np.asarray(c2w[k], dtype=np.float64).copy() for k in self.ids}
        if not loops or len(self.ids) < 2:
            return GraphSolution(out)
        reg = o3d.pipelines.registration
        pg = self.pose_graph(c2w, loops)
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=max_correspondence_distance,
            edge_prune_threshold=edge_prune_threshold,
            preference_loop_closure=preference_loop_closure,
            reference_node=reference_node,
        )
        crit = reg.GlobalOptimizationConvergenceCriteria()
        crit.max_iteration = max_iterations
        level = o3d.utility.get_verbosity_level()
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        try:
            reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(), crit, option)
        finally:
            o3d.utility.set_verbosity_level(level)
        # Open3D removes pruned edges; the uncertain edges left keep their order
        left = [(e.source_node_id, e.target_node_id, e.confidence) for e in pg.edges if e.uncertain]
        index = {k: n for n, k in enumerate(self.ids)}
        sol = GraphSolution({k: np.asarray(pg.nodes[n].pose).copy() for k, n in index.items()})
        j = 0
        for e in loops:
            if j < len(left) and left[j][:2] == (index[e.source], index[e.target]):
                e.weight = float(left[j][2])
                sol.kept.append(e)
                j += 1
            else:
                e.pruned, e.weight = True, 0.0
                sol.pruned.append(e)
        if not sol.kept:  # every loop pruned: the graph changes nothing
            sol.c2w = out
        return sol

    # checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "ids": list(self.ids),
            "odometry_information": [i.copy() for i in self.odometry_information],
            "loops": [e.to_dict() for e in self.loops],
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> KeyframeGraph:
        g = cls()
        g.ids = [int(k) for k in d.get("ids", [])]
        g.odometry_information = [
            np.asarray(i, dtype=np.float64).copy() for i in d.get("odometry_information", [])
        ]
        g.loops = [LoopEdge.from_dict(e) for e in d.get("loops", [])]
        return g


def write_pose_graph(path: Path, graph: KeyframeGraph, c2w: dict[int, np.ndarray]) -> None:
    """``RUN/posegraph.json`` in Open3D's own format (``open3d.io.read_pose_graph`` reads it):
    nodes = keyframe c2w in keyframe order, odometry edges, then every loop edge that was not
    pruned (``uncertain`` true). Written to a temporary file and renamed."""
    import open3d as o3d

    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    pg = graph.pose_graph(c2w)
    tmp.unlink(missing_ok=True)
    o3d.io.write_pose_graph(str(tmp), pg)  # returns None in open3d 0.19+; check the file
    if not tmp.is_file():
        from sgtool.errors import OutputError

        raise OutputError(f"{path}: could not write the pose graph; check the folder")
    os.replace(tmp, path)
