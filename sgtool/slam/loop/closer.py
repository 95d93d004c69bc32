"""The loop closer: what the SLAM pipeline calls for loop closure and relocalisation.

:class:`LoopCloser` holds the keyframe database (:mod:`.database`), the keyframe pose graph
(:mod:`.graph`) and the log of every tested candidate (``RUN/loops.jsonl``). The pipeline
calls it at three points and never otherwise:

- :meth:`LoopCloser.on_keyframe` after a frame became a keyframe (and was mapped): the
  keyframe is described and added to the database and the graph (odometry edge from the
  previous keyframe, its information from the two point clouds); candidates older than the
  ``loop.exclude_recent`` newest keyframes come from appearance (bag of words, ignores the
  pose) and from pose proximity with co-visibility; they are verified best first
  (:func:`.verify.register`) until ``loop.max_accepted`` are accepted, and logged. Accepted
  loops enter the graph as uncertain edges; unless the trajectory already satisfies them
  (within ``loop.min_correction_m`` RMS, :meth:`LoopCloser._disagreement_m`: then they wait
  for the next solve), the graph is solved (LM + line process) and, when the solution moves
  a keyframe by at least ``loop.min_correction_m``, the map is corrected (:mod:`.correction`):
  the trajectory follows the keyframes, Gaussians move with their anchor frame, duplicates
  are removed and the moved keyframes get ``loop.correction_iterations`` mapping iterations
  each.
- :meth:`LoopCloser.on_lost` when tracking failed or the frame had no valid depth: the
  frame is ``lost`` (the pipeline then guesses the next frame at the last good pose); from
  the ``loop.relocalise_after``-th lost frame in a row on, a frame with depth is registered
  against the keyframes its appearance retrieves (and the keyframes nearest to the last good
  pose); an accepted registration gives its pose (``relocalised``, not mapped) and the next
  frame tracks from it.
- :meth:`LoopCloser.finish` after the last frame: one more solve (and correction).

A loop the graph prunes changes nothing; a run that accepts no loop keeps today's
trajectory bit for bit (nothing here writes to the pipeline before a loop is accepted or a
frame is relocalised). Library code: the pipeline is passed in, never imported.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from sgtool.config import LoopConfig
from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.slam.loop.correction import (
    corrected_trajectory,
    frame_corrections,
    merge_duplicates,
    move_gaussians,
    moved_frames,
)
from sgtool.slam.loop.graph import KeyframeGraph, LoopEdge

log = logging.getLogger(__name__)

__all__ = ["LoopCloser", "database_bytes_estimate", "memory_available_bytes"]

#: bytes of one database keyframe beyond its points and keypoints (pose, bag of words, ...)
ENTRY_OVERHEAD_BYTES = 8192


def database_bytes_estimate(cfg: LoopConfig, keyframes: int) -> int:
    """Upper estimate of the keyframe database's memory for ``keyframes`` keyframes:
    points, normals, colours (3 x 3 float32 each) plus keypoints (2 + 3 float32 + 32 bytes
    of ORB descriptor) plus :data:`ENTRY_OVERHEAD_BYTES`."""
    per = cfg.max_points * 36 + cfg.num_features * (8 + 12 + 32) + ENTRY_OVERHEAD_BYTES
    return int(per) * int(keyframes)


def memory_available_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (bytes), None where that is not readable."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


@dataclass
class _Tested:
    """One verified candidate, before its row is written (``loops.jsonl``)."""

    row: dict[str, Any]
    edge: LoopEdge | None


class LoopCloser:
    """Keyframe database + pose graph + candidate log (see the module docstring).

    Args:
        cfg: the ``[loop]`` section.
        camera: intrinsics at the SLAM resolution.
        timer: the pipeline's :class:`~sgtool.slam.timing.PhaseTimer` (phases ``loop_*``,
            ``relocalise``).
        expected_keyframes: keyframes the run will make (for the memory guard; 0 = skip it).
        seed: the run's seed (the database's vocabulary learning).
    """

    def __init__(
        self, cfg: LoopConfig, camera: Camera, timer, expected_keyframes: int = 0, seed: int = 0
    ):
        from sgtool.slam.loop.database import KeyframeDatabase

        self.cfg = cfg
        self.camera = camera
        self.timer = timer
        self.db = KeyframeDatabase(
            camera, max_points=cfg.max_points, num_features=cfg.num_features, seed=seed
        )
        self.graph = KeyframeGraph()
        self.rows: list[dict[str, Any]] = []  # loops.jsonl, one per tested candidate
        self.solves = 0
        self.corrections = 0
        self.merged = 0  # Gaussians removed as duplicates
        if expected_keyframes:
            self.check_memory(expected_keyframes)

    # memory guard --------------------------------------------------------------------------
    def check_memory(self, keyframes: int) -> None:
        """ConfigError (before the run starts) when the database of ``keyframes`` keyframes
        would not fit in ``loop.max_database_mb`` (0: the memory available now)."""
        need = database_bytes_estimate(self.cfg, keyframes)
        limit = self.cfg.max_database_mb * 2**20 or memory_available_bytes()
        if limit and need > limit:
            raise ConfigError(
                f"loop closure: the keyframe database of {keyframes} keyframes would need "
                f"{need / 2**20:.0f} MiB, more than the {limit / 2**20:.0f} MiB "
                f"{'allowed by loop.max_database_mb' if self.cfg.max_database_mb else 'available'}"
                "; lower loop.max_points / loop.num_features, raise keyframes.every, or use "
                "data.max_frames"
            )

    # counters ------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """metrics.json keys: candidates tested / accepted / pruned by the graph, frames
        relocalised (relocalisation attempts are in loops.jsonl but not in loops_*)."""
        loops = [r for r in self.rows if r["source_kind"] != "relocalisation"]
        return {
            "loops_tested": len(loops),
            "loops_accepted": sum(1 for r in loops if r["accepted"]),
            "loops_pruned": sum(1 for r in loops if r["pruned"]),
            "relocalisations": sum(
                1 for r in self.rows if r["source_kind"] == "relocalisation" and r["accepted"]
            ),
            "loop_corrections": self.corrections,
            "loop_merged_gaussians": self.merged,
        }

    # the pipeline's hooks ------------------------------------------------------------------
    def on_keyframe(self, pipe, frame) -> None:
        """Frame ``frame.index`` just became a keyframe of ``pipe`` (and was mapped)."""
        from sgtool.slam.loop.retrieval import appearance_candidates, pose_candidates

        cfg, tm = self.cfg, self.timer
        i = int(frame.index)
        c2w = pipe.poses[i]
        with tm("loop_detect"):
            entry = self.db.describe(i, *_images(frame), c2w)
            recent = (
                set(self.db.ids()[-(cfg.exclude_recent - 1) :]) if cfg.exclude_recent > 1 else set()
            )
            cands = []
            if len(self.db) >= cfg.exclude_recent:
                cands = appearance_candidates(
                    self.db, entry, exclude_ids=recent, top_k=cfg.top_k, min_score=cfg.min_score
                )
                seen = {c.kf_id for c in cands}
                near = pose_candidates(
                    self.db, entry, exclude_ids=recent | seen,
                    max_distance_m=cfg.pose_max_distance_m,
                    max_angle_deg=cfg.pose_max_angle_deg,
                    min_covisibility=cfg.min_covisibility, top_k=cfg.top_k,
                )  # fmt: skip
                cands += [c for c in near if c.kf_id not in seen]
        with tm("loop_graph"):
            info = None
            if self.graph.ids:
                prev = self.db[self.graph.ids[-1]]
                rel = np.linalg.inv(c2w) @ pipe.poses[prev.kf_id]
                info = odometry_information(prev, entry, rel, cfg.max_correspondence_distance)
            self.graph.add_keyframe(i, info)
        with tm("loop_detect"):
            self.db.add(entry)
        accepted = []
        for cand in cands:  # best first; enough accepted loops end the verification
            if cfg.max_accepted and len(accepted) >= cfg.max_accepted:
                break
            target = self.db[cand.kf_id]
            init = np.linalg.inv(target.c2w) @ c2w if cand.source == "pose" else None
            tested = self._verify(entry, target, init, cand.source, cand.score)
            if tested.edge is not None:
                accepted.append(tested.edge)
        if accepted:
            for e in accepted:
                self.graph.add_loop(e)
            # loops the trajectory already satisfies cannot move a keyframe by
            # min_correction_m: they wait in the graph for the next solve (or the last)
            if max(self._disagreement_m(pipe, e) for e in accepted) >= cfg.min_correction_m:
                self._solve_and_correct(pipe, i)

    def on_lost(self, pipe, frame, stats, pose: np.ndarray) -> np.ndarray:
        """Tracking failed on ``frame`` (or it had no valid depth): mark it lost and, from
        the ``relocalise_after``-th lost frame in a row on, try to relocalise it. Returns the
        pose to keep (the recovered one, with ``stats.relocalised`` set, or ``pose``)."""
        from sgtool.slam.loop.retrieval import appearance_candidates

        stats.lost = True
        cfg = self.cfg
        streak = 1
        for s in reversed(pipe.stats):
            if not s.lost:
                break
            streak += 1
        if stats.skipped or not cfg.relocalise or streak < cfg.relocalise_after or not self.db:
            return pose
        i = int(frame.index)
        with self.timer("relocalise"):
            query = self.db.describe(i, *_images(frame), pose)
            cands = appearance_candidates(
                self.db, query, exclude_ids=set(), top_k=cfg.top_k, min_score=cfg.min_score
            )
            # the keyframes nearest to the last pose believed: a short loss returns near them
            near = _nearest_keyframes(self.db, pose, cfg.top_k, {c.kf_id for c in cands})
        for kf_id in [c.kf_id for c in cands] + near:
            target = self.db[kf_id]
            init = np.linalg.inv(target.c2w) @ pose if kf_id in near else None
            with self.timer("relocalise"):
                tested = self._verify(query, target, init, "relocalisation", None, phase=None)
            if tested.edge is not None:
                stats.lost, stats.relocalised = False, True
                msg = f"frame {i}: relocalised against keyframe {kf_id} after {streak} lost frames"
                log.info(msg)
                return target.c2w @ tested.edge.T_target_source
        return pose

    def finish(self, pipe) -> None:
        """After the last frame: one more solve over every active loop (and its correction)."""
        if self.graph.active_loops:
            self._solve_and_correct(pipe, pipe.next_frame)

    # internals -----------------------------------------------------------------------------
    def _verify(self, source, target, init, kind: str, score, phase: str | None = "loop_verify"):
        from sgtool.slam.loop.verify import register

        cfg = self.cfg

        def run():
            return register(
                source, target, init=init, min_inliers=cfg.min_inliers,
                min_fitness=cfg.min_fitness, max_rmse_m=cfg.max_rmse_m,
            )  # fmt: skip

        if phase is None:
            reg = run()
        else:
            with self.timer(phase):
                reg = run()
        row = {
            "source": int(source.kf_id),
            "target": int(target.kf_id),
            "source_kind": kind,
            "score": None if score is None else float(score),
            "accepted": bool(reg.accepted),
            "pruned": False,
            "reason": str(reg.reason),
            "fitness": float(reg.fitness),
            "inlier_rmse_m": float(reg.inlier_rmse_m),
            "feature_inliers": int(reg.feature_inliers),
        }
        self.rows.append(row)
        edge = None
        if reg.accepted:
            T = np.asarray(reg.T_target_source, np.float64)
            info = np.asarray(reg.information, np.float64)
            edge = LoopEdge(int(source.kf_id), int(target.kf_id), T, info)
        return _Tested(row, edge)

    def _disagreement_m(self, pipe, edge: LoopEdge) -> float:
        """RMS distance (m) between the source keyframe's points placed in the target camera
        by the loop and by the current trajectory (0: the trajectory satisfies the loop)."""
        pts = self.db[edge.source].points.astype(np.float64)
        if not len(pts):
            return float("inf")
        T_now = np.linalg.inv(pipe.poses[edge.target]) @ pipe.poses[edge.source]
        D = T_now - edge.T_target_source
        diff = pts @ D[:3, :3].T + D[:3, 3]
        return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))

    def _solve_and_correct(self, pipe, frame_index: int) -> None:
        cfg, tm = self.cfg, self.timer
        old = {k: pipe.poses[k].copy() for k in self.graph.ids}
        with tm("loop_graph"):
            sol = self.graph.optimise(
                old, max_correspondence_distance=cfg.max_correspondence_distance,
                edge_prune_threshold=cfg.edge_prune_threshold,
                preference_loop_closure=cfg.preference_loop_closure,
            )  # fmt: skip
        self.solves += 1
        for e in sol.pruned:  # the newest unpruned row of that pair is the one the edge came from
            for r in reversed(self.rows):
                if (r["source"], r["target"]) == (e.source, e.target) and r["accepted"]:
                    r["pruned"] = True
                    r["reason"] = "pruned by the pose graph"
                    break
        if not sol.kept:
            log.info("frame %d: every loop was pruned; nothing corrected", frame_index)
            return
        shift = max(
            float(np.linalg.norm(sol.c2w[k][:3, 3] - old[k][:3, 3])) for k in self.graph.ids
        )
        if shift < cfg.min_correction_m:
            return
        with tm("loop_correct"):
            before = [p.copy() for p in pipe.poses]
            pipe.poses = corrected_trajectory(pipe.poses, old, sol.c2w)
            deltas = frame_corrections(before, pipe.poses)
            moved = move_gaussians(pipe.gmap, deltas)
            for kf in list(pipe.keyframes) + list(pipe.ba_frames):
                kf.set_c2w(torch.from_numpy(pipe.poses[kf.frame_index]))
            self.db.update_poses({k: pipe.poses[k] for k in self.db.ids()})
            merged = 0
            if cfg.merge_distance_factor > 0:
                gap = cfg.exclude_recent * max(1, pipe.cfg.keyframes.every)
                merged = merge_duplicates(
                    pipe.gmap, moved_frames(deltas), min_frame_gap=gap,
                    distance_factor=cfg.merge_distance_factor,
                )  # fmt: skip
        self.corrections += 1
        self.merged += merged
        log.info(
            "frame %d: loop closed (%d loops, largest keyframe shift %.1f cm); %d Gaussians "
            "moved, %d duplicates removed", frame_index, len(sol.kept), 100 * shift, moved, merged,
        )  # fmt: skip
        self._refine(pipe, deltas, frame_index)

    def _refine(self, pipe, deltas: np.ndarray, frame_index: int) -> None:
        """``loop.correction_iterations`` mapping iterations on each of the
        ``loop.correction_keyframes`` keyframes that moved most (the others as its window)."""
        cfg = self.cfg
        if cfg.correction_iterations <= 0 or cfg.correction_keyframes <= 0:
            return
        shift = {
            j: float(np.abs(deltas[kf.frame_index] - np.eye(4)).max())
            for j, kf in enumerate(pipe.keyframes)
            if kf.frame_index < len(deltas)
        }
        order = sorted((j for j in shift if shift[j] > 0), key=lambda j: (-shift[j], j))
        picked = order[: cfg.correction_keyframes]
        if not picked:
            return
        rng = np.random.default_rng([int(pipe.cfg.seed), int(frame_index), 27])
        views = [pipe.keyframes[j] for j in picked]
        for k, kf in enumerate(views):
            window = views[:k] + views[k + 1 :]
            pipe.mapper.optimize(
                pipe.gmap, pipe.classifier, kf, window, cfg.correction_iterations, rng
            )
        if pipe.cfg.prune.enabled:
            pipe.prune.step_post_mapping(pipe.gmap, pipe.scene_radius)

    # snapshots and checkpoints -------------------------------------------------------------
    def frozen(self) -> LoopCloser:
        """A copy that later calls cannot change (database entries are shared: they are
        never edited in place, only their poses replaced)."""
        out = copy.copy(self)
        out.db = _frozen_database(self.db)
        out.graph = KeyframeGraph.from_state_dict(self.graph.state_dict())
        out.rows = [dict(r) for r in self.rows]
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "database": self.db.state_dict(),
            "graph": self.graph.state_dict(),
            "rows": [dict(r) for r in self.rows],
            "solves": self.solves,
            "corrections": self.corrections,
            "merged": self.merged,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        from sgtool.slam.loop.database import KeyframeDatabase

        self.db = KeyframeDatabase.from_state_dict(d["database"], self.camera)
        self.graph = KeyframeGraph.from_state_dict(d["graph"])
        self.rows = [dict(r) for r in d.get("rows", [])]
        self.solves = int(d.get("solves", 0))
        self.corrections = int(d.get("corrections", 0))
        self.merged = int(d.get("merged", 0))


def _images(frame) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] float32, depth [H, W] float32) of a SlamFrame as numpy."""
    return frame.rgb.detach().cpu().numpy(), frame.depth.detach().cpu().numpy()


def _nearest_keyframes(db, c2w: np.ndarray, k: int, exclude: set[int]) -> list[int]:
    """The ``k`` database keyframes whose camera centre is nearest to ``c2w``'s."""
    ids = [j for j in db.ids() if j not in exclude]
    d = [float(np.linalg.norm(db[j].c2w[:3, 3] - c2w[:3, 3])) for j in ids]
    return [ids[n] for n in np.argsort(d, kind="stable")[:k]]


def odometry_information(source, target, T_target_source: np.ndarray, max_distance: float):
    """[6, 6] information of the odometry edge between two database keyframes: Open3D's
    ``get_information_matrix_from_point_clouds`` on their camera-frame point clouds at the
    trajectory's relative pose, computed by :func:`~sgtool.slam.loop.verify.information_matrix`
    (Open3D's own function sums in a thread-dependent order: the last bits differed between
    two identical runs, and with them the pose-graph solve and every later pose)."""
    from sgtool.slam.loop.verify import information_matrix

    info = information_matrix(source, target, np.asarray(T_target_source, np.float64), max_distance)
    if not np.isfinite(info).all() or info[3:, 3:].trace() <= 0:  # no overlap: a weak prior
        return np.eye(6)
    return info


def _frozen_database(db):
    """A copy of ``db`` whose containers are its own (entries shallow-copied, so replacing
    an entry's pose later does not reach the copy)."""
    out = copy.copy(db)
    for name, value in vars(db).items():
        if isinstance(value, dict):
            setattr(out, name, {k: _entry_copy(v) for k, v in value.items()})
        elif isinstance(value, list):
            setattr(out, name, [_entry_copy(v) for v in value])
        elif isinstance(value, np.ndarray):
            setattr(out, name, value.copy())
    return out


def _entry_copy(v):
    if hasattr(v, "c2w") and hasattr(v, "kf_id"):
        e = copy.copy(v)
        e.c2w = np.array(v.c2w, copy=True)
        return e
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, list | dict):
        return copy.copy(v)
    return v
