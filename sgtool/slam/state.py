"""The SLAM loop's mutable state in one place: :class:`SlamState` (and :class:`FrameStats`).

Everything :meth:`SlamPipeline.step <sgtool.slam.pipeline.SlamPipeline.step>` changes lives
here, so the three things that must see all of it are written once against this dataclass:
the checkpoint (:meth:`SlamState.record` / :meth:`SlamState.restore_record`), and the
snapshot the loop takes before each frame to undo a frame interrupted by Ctrl-C or a corrupt
frame (:meth:`SlamState.snapshot`). T processed frames so far.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from sgtool.map.gaussian_map import GaussianMap
from sgtool.run_folder import SlamRecord
from sgtool.slam.keyframes import Keyframe


@dataclass
class FrameStats:
    index: int
    seconds: float = 0.0
    track_loss: float = math.nan
    track_initial_loss: float = math.nan
    track_failed: bool = False
    track_recovered: bool = False  # the best-loss start failed, a retry from another worked
    track_reason: str = ""  # why tracking failed (or why the first start failed)
    track_start: str = ""  # initial guess the kept track started from: velocity / odometry
    track_iterations: int = 0
    track_inlier_share: float = math.nan  # tracked pixels within inlier_depth_m in depth
    odometry_fitness: float = math.nan  # share of pixels Open3D's odometry matched
    skipped: bool = False
    mapped: bool = False
    keyframe: bool = False
    held_out: bool = False
    added: int = 0
    removed: int = 0
    optimised: int = 0  # Gaussians the frame's mapping call optimised (its views' visible
    # subset; -1 = the whole map, gsplat; 0 = not mapped)
    num_gaussians: int = 0
    ba: str = ""  # bundle adjustment after this frame: "accepted: ..." / "reverted: ..." /
    # "skipped: ..." with the reason ("" = no call)
    lost: bool = False  # loop closure: tracking failed and relocalisation did not (yet) find
    # the pose; the frame is not mapped
    relocalised: bool = False  # loop closure: the pose came from relocalisation against a
    # keyframe (tracking had failed); not mapped, the next frame tracks from it
    warnings: list[str] = field(default_factory=list)


def _frozen(value):
    """A copy of one state value that later steps cannot change: maps and poses are copied,
    keyframes shallow-copied with their own ``c2w`` (BA moves poses in place; images are
    never edited, so they are shared), the classifier deep-copied; scalars as they are."""
    if isinstance(value, list):
        return [_frozen(v) for v in value]
    if isinstance(value, GaussianMap):
        return value.detached()
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, Keyframe):
        kf = copy.copy(value)
        kf.c2w = value.c2w.detach().clone()
        return kf
    if isinstance(value, torch.nn.Module):
        return copy.deepcopy(value)
    if hasattr(value, "frozen"):  # the loop closer: copies what later steps change
        return value.frozen()
    return value  # numbers, None and FrameStats (never changed once appended)


@dataclass
class SlamState:
    """What the SLAM loop has built so far (T processed frames)."""

    gmap: GaussianMap  # the map
    classifier: torch.nn.Linear | None  # head F -> C (None without semantics)
    initialised: bool = False  # the map exists (a frame with valid depth was seen)
    poses: list[np.ndarray] = field(default_factory=list)  # T [4, 4] float64 c2w
    timestamps: list[float] = field(default_factory=list)  # T seconds
    gt_poses: list[np.ndarray | None] = field(default_factory=list)  # T [4, 4] or None
    keyframes: list[Keyframe] = field(default_factory=list)
    ba_frames: list[Keyframe] = field(default_factory=list)  # non-keyframes since the last BA
    stats: list[FrameStats] = field(default_factory=list)  # T
    track_losses: list[float] = field(default_factory=list)  # final loss of each good track
    scene_radius: float = 0.0  # metres: max depth of the first frame / 3
    ba_seconds: float = 0.0  # time spent in bundle adjustment
    elapsed: float = 0.0  # seconds spent in step()
    next_frame: int = 0  # index of the next frame to process (== T)
    loop: Any = None  # the LoopCloser (sgtool/slam/loop/closer.py) when loop.enabled

    def snapshot(self) -> SlamState:
        """A copy that later steps cannot change (images are shared, they are never edited)."""
        return SlamState(**{f.name: _frozen(getattr(self, f.name)) for f in fields(self)})

    def restore(self, snap: SlamState) -> None:
        """Go back to ``snap`` (from :meth:`snapshot`) in place; the classifier module stays
        the same object (its parameters are loaded)."""
        clf = self.classifier
        if clf is not None and snap.classifier is not None:
            clf.load_state_dict(snap.classifier.state_dict())
        for f in fields(self):
            setattr(self, f.name, getattr(snap, f.name))
        self.classifier = clf

    def record(
        self,
        holdout: list[int],
        backend: str,
        semantics: str,
        prototypes,
        seed: int,
        timing_s: dict[str, float] | None = None,
    ):
        """The checkpoint's ``extra`` for this state (:class:`~sgtool.run_folder.SlamRecord`);
        ``timing_s`` is the pipeline's per-phase seconds so far."""
        return SlamRecord(
            holdout=[i for i in holdout if i < len(self.poses)],
            frame_stats=[vars(s).copy() for s in self.stats],
            track_losses=list(self.track_losses),
            gt_c2w=[None if g is None else g.copy() for g in self.gt_poses],
            scene_radius=self.scene_radius,
            ba_seconds=self.ba_seconds,
            elapsed_s=self.elapsed,
            timing_s=dict(timing_s or {}),
            initialised=self.initialised,
            backend=backend,
            semantics=semantics,
            prototypes=None if prototypes is None else prototypes.cpu(),
            rng={"scheme": "numpy default_rng([seed, frame_index])", "seed": seed},
            keyframe_c2w=[kf.c2w.detach().cpu() for kf in self.keyframes],
            ba_frames=[f.frame_index for f in self.ba_frames],
            loop=None if self.loop is None else self.loop.state_dict(),
        )

    def restore_record(self, rec: SlamRecord, c2w: np.ndarray, timestamps: list[float]) -> None:
        """Poses, timestamps and the scalars of a checkpoint (map, classifier, keyframes and
        BA frames are restored by the pipeline, which reloads their images)."""
        self.poses = [p.copy() for p in np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)]
        self.timestamps = [float(t) for t in timestamps]
        self.gt_poses = list(rec.gt_c2w)
        self.stats = [FrameStats(**s) for s in rec.frame_stats]
        self.track_losses = list(rec.track_losses)
        self.scene_radius = rec.scene_radius
        self.ba_seconds = rec.ba_seconds
        self.elapsed = rec.elapsed_s
        self.initialised = rec.initialised
