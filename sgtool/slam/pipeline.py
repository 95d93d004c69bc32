"""The SLAM loop: track every frame, map every k-th, keep keyframes, checkpoint, resume.

``SlamPipeline(config, sequence)`` exposes ``run()`` (all remaining frames, with checkpoints
when given a run folder) and ``step(frame)`` (one frame). Tracking and mapping sit behind the
small :class:`~sgtool.slam.tracker.Tracker` and :class:`~sgtool.slam.mapper.Mapper` objects and
densify / prune behind strategy objects, so a variant replaces one of them, not the loop.

Per processed frame i (index into the start/stride-selected frames):

1. frame 0 (the first with valid depth): pose = ground truth if known (else identity), the
   map is initialised by back-projecting every valid pixel, then mapped.
2. later frames: constant-velocity guess ``c2w_{i-1} (c2w_{i-2}^-1 c2w_{i-1})``, tracking;
   a failed track (non-finite loss, jump beyond the bounds, exploding loss) logs a warning
   and keeps the guess. A frame without valid depth is skipped with a warning (its pose is the
   guess and it is never mapped).
3. every ``mapping.every`` frames (not held-out ones): densify at the estimated pose, pick the
   keyframe window by overlap, optimise the map, prune.
4. every ``keyframes.every`` frames (not held out): the frame becomes a keyframe.
5. bundle adjustment (``ba.enabled``, every ``ba.every`` frames and, with ``ba.final``, after
   the last frame), see :meth:`_bundle_adjust`. With ``ba.recent_frames`` > 0 the non-keyframe
   frames since the previous call are kept (images at the SLAM resolution) and up to that many
   of them, evenly spaced, are refined too.

Determinism: every random choice uses ``numpy.random.default_rng([seed, i])``, so a run
resumed from a checkpoint repeats the uninterrupted run exactly on CPU.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgtool import __version__
from sgtool.config import SlamConfig
from sgtool.data.types import Sequence
from sgtool.errors import DataError, RunFolderError, SgtoolError
from sgtool.geometry.se3 import c2w_to_w2c, matrix_to_quaternion, quaternion_to_matrix
from sgtool.map.densify import DensifyStrategy
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame
from sgtool.map.prune import PruneStrategy
from sgtool.render import render, resolve_backend
from sgtool.semantics import make_source
from sgtool.semantics.prototypes import feature_targets
from sgtool.slam.frames import SlamFrame, prepare_frame, slam_camera
from sgtool.slam.keyframes import Keyframe, select_window
from sgtool.slam.mapper import Mapper
from sgtool.slam.tracker import Tracker

log = logging.getLogger(__name__)

#: a frame with less than this fraction of valid-depth pixels is skipped
MIN_VALID_FRACTION = 0.01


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
    num_gaussians: int = 0
    warnings: list[str] = field(default_factory=list)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class SlamPipeline:
    """Semantic Gaussian SLAM over one sequence (see the module docstring).

    Args:
        config: resolved :class:`~sgtool.config.SlamConfig`.
        sequence: any :class:`~sgtool.data.types.Sequence`.
        sequence_format: recorded in the checkpoint ("replica", "tum", ...).
    """

    def __init__(self, config: SlamConfig, sequence: Sequence, sequence_format: str = ""):
        self.cfg = config
        self.sequence = sequence
        self.sequence_format = sequence_format or getattr(sequence, "format_name", "")
        self.device = resolve_device(config.device)
        d = config.data
        ids = list(range(d.start, len(sequence), d.stride))
        if d.max_frames:
            ids = ids[: d.max_frames]
        if not ids:
            raise DataError(
                f"{sequence.path}: no frames selected (start={d.start}, stride={d.stride})"
            )
        self.source_ids = ids
        self.camera = slam_camera(sequence.camera, d)
        self.backend = resolve_backend(config.render.backend, self.device)
        self.semantics = make_source(
            config.semantics.source, sequence.class_names, config.semantics.num_features,
            config.seed, self.device, str(sequence.path), config.semantics.seg_model,
            config.semantics.backbone_weights,
        )  # fmt: skip
        self.tracker = Tracker(config.tracking, self.camera, self.backend, config.render.near)
        self.mapper = Mapper(config.mapping, self.camera, self.backend, config.render.near)
        dc = config.densify
        self.densify = DensifyStrategy(
            dc.sil_threshold, dc.depth_error_factor, dc.subsample, dc.init_opacity, dc.radius_factor
        )
        self.prune = PruneStrategy(config.prune.min_opacity, config.prune.max_radius_fraction)
        self.classifier: torch.nn.Linear | None = self.semantics.make_classifier(
            config.semantics.classifier_init_scale
        )
        self.gmap = GaussianMap.empty(config.semantics.num_features, self.device)
        self.initialised = False
        self.poses: list[np.ndarray] = []  # [4, 4] float64 c2w per processed frame
        self.timestamps: list[float] = []
        self.gt_poses: list[np.ndarray | None] = []
        self.keyframes: list[Keyframe] = []
        self.ba_frames: list[Keyframe] = []  # non-keyframe frames since the last BA call
        self.stats: list[FrameStats] = []
        self.track_losses: list[float] = []
        self.scene_radius = 0.0
        self.ba_seconds = 0.0
        self.elapsed = 0.0
        self.next_frame = 0
        self._odo_ref: tuple[int, np.ndarray, np.ndarray] | None = None  # odometry reference
        self._odo_cur: tuple[int, np.ndarray, np.ndarray] | None = None  # odometry-size frame
        od = config.tracking.odometry_downscale  # intrinsics of the odometry images:
        odc = dataclasses.replace(d, downscale=od)
        self.odometry_camera = slam_camera(sequence.camera, odc) if od else self.camera

    # frames -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.source_ids)

    def load_frame(self, i: int) -> SlamFrame:
        """Processed frame ``i`` at the SLAM resolution on the SLAM device."""
        raw = self.sequence[self.source_ids[i]]
        return prepare_frame(raw, i, self.sequence.camera, self.cfg.data, self.device)

    def is_held_out(self, i: int) -> bool:
        k = self.cfg.eval.holdout_every
        return k > 0 and i > 0 and i % k == 0

    @property
    def holdout(self) -> list[int]:
        return [i for i in range(len(self)) if self.is_held_out(i)]

    def _targets(self, frame: SlamFrame):
        labels, feat = self.semantics.targets(
            frame.labels, tuple(frame.depth.shape), frame.rgb, frame.depth, frame.index
        )
        return labels, feat

    def _keyframe_of(self, frame: SlamFrame, c2w: np.ndarray) -> Keyframe:
        labels, feat = self._targets(frame)
        return Keyframe(
            frame_index=frame.index,
            c2w=torch.from_numpy(c2w).float().to(self.device),
            rgb=frame.rgb,
            depth=frame.depth,
            labels=labels if self.semantics.enabled else None,
            feature_target=feat,
        )

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([int(self.cfg.seed), int(i)])

    # the loop ---------------------------------------------------------------------------
    def guess_pose(self, i: int) -> np.ndarray:
        """Constant-velocity guess for frame i from the poses of frames i-1 and i-2."""
        if i == 0 or not self.poses:
            return np.eye(4)
        prev = self.poses[i - 1]
        if i < 2 or not self.cfg.tracking.constant_velocity:
            return prev.copy()
        rel = np.linalg.inv(self.poses[i - 2]) @ prev
        return prev @ rel

    def step(self, frame: SlamFrame) -> FrameStats:
        """Process the next frame (``frame.index`` must equal ``self.next_frame``)."""
        if frame.index != self.next_frame:
            raise ValueError(f"step expected frame {self.next_frame}, got {frame.index}")
        t0 = time.perf_counter()
        i = frame.index
        st = FrameStats(index=i, held_out=self.is_held_out(i))
        rng = self._rng(i)
        guess = self.guess_pose(i)
        bad = frame.valid_fraction < MIN_VALID_FRACTION
        if bad:
            msg = f"frame {i}: no valid depth ({frame.valid_fraction:.1%} valid pixels); skipped"
            log.warning(msg)
            st.warnings.append(msg)
            st.skipped = True
            pose = guess
        elif not self.initialised:
            pose = guess
            if self.cfg.tracking.use_gt_first_pose and frame.gt_c2w is not None and i == 0:
                pose = frame.gt_c2w.copy()
            self._initialise(frame, pose)
            st.added = len(self.gmap)
            st.mapped = st.keyframe = True
        else:
            ref = float(np.median(self.track_losses[-10:])) if len(self.track_losses) >= 3 else None
            guesses = [("velocity", torch.from_numpy(guess))]
            fitness: dict[str, float] = {}  # odometry guess name -> matched share
            if self.cfg.tracking.odometry != "off":
                odo, fitness = self._odometry_guesses(frame, guess)
                guesses += [(name, torch.from_numpy(c2w)) for name, c2w in odo]
            if len(guesses) == 1:
                res = self.tracker.track(
                    self.gmap, frame.rgb, frame.depth, guesses[0][1], reference_loss=ref
                )
                res.start = "velocity"
            else:
                if self.cfg.tracking.start == "odometry":  # odometry first, velocity the retry
                    guesses = guesses[1:] + guesses[:1]
                res = self.tracker.track_from(
                    self.gmap, frame.rgb, frame.depth, guesses, ref,
                    by_loss=self.cfg.tracking.start == "lowest_loss",
                )  # fmt: skip
            passes = self.cfg.tracking.no_velocity_passes if len(self.poses) < 2 else 1
            for _ in range(passes - 1):  # the static guess may be far: re-pick the pixels
                if res.failed:
                    break
                again = self.tracker.track(self.gmap, frame.rgb, frame.depth, res.c2w, ref)
                if again.failed:
                    break
                again.initial_loss, again.start = res.initial_loss, res.start
                again.recovered, again.first_reason = res.recovered, res.first_reason
                res = again
            st.track_loss, st.track_initial_loss = res.loss, res.initial_loss
            st.track_start, st.track_iterations = res.start, res.iterations
            st.track_inlier_share = res.inlier_share
            if fitness:  # of the odometry the track started from, else of the first method
                st.odometry_fitness = fitness.get(res.start, next(iter(fitness.values())))
            if res.failed:
                st.track_reason = res.reason if len(guesses) == 1 else res.first_reason
                if len(guesses) > 1 and res.reason != st.track_reason:
                    st.track_reason += f"; {res.start}: {res.reason}"
                msg = f"frame {i}: tracking failed ({st.track_reason}); not mapped"
                log.warning(msg)
                st.warnings.append(msg)
                st.track_failed = True
            else:
                if res.recovered:
                    st.track_recovered = True
                    st.track_reason = res.first_reason
                    msg = f"frame {i}: tracking recovered from {res.start} ({res.first_reason})"
                    log.info(msg)
                self.track_losses.append(res.loss)
            pose = res.c2w.cpu().numpy().astype(np.float64)
        if self.cfg.tracking.odometry in ("previous", "both") and not bad and not st.track_failed:
            self._odo_ref = (i, *self._odometry_images(frame))
        self.poses.append(pose)
        self.timestamps.append(frame.timestamp)
        self.gt_poses.append(frame.gt_c2w)

        if not bad and not st.mapped and not st.held_out and not st.track_failed:
            if i % self.cfg.mapping.every == 0:
                st.added, st.removed = self._map(frame, pose, rng, self.cfg.mapping.iterations)
                st.mapped = True
            if i % self.cfg.keyframes.every == 0:
                self.keyframes.append(self._keyframe_of(frame, pose))
                st.keyframe = True
        bc = self.cfg.ba
        if (
            bc.enabled and bc.recent_frames > 0 and not bad and not st.keyframe
            and not st.held_out and not st.track_failed
        ):  # fmt: skip
            self.ba_frames.append(self._keyframe_of(frame, pose))
        due = i % bc.every == 0 or (bc.final and i == len(self) - 1)
        if bc.enabled and i > 0 and due and len(self.keyframes) > 1:
            self._bundle_adjust()
        st.num_gaussians = len(self.gmap)
        self.next_frame = i + 1
        st.seconds = time.perf_counter() - t0
        self.elapsed += st.seconds
        self.stats.append(st)
        return st

    def _odometry_guesses(
        self, frame: SlamFrame, guess: np.ndarray
    ) -> tuple[list[tuple[str, np.ndarray]], dict[str, float]]:
        """Initial guesses from Open3D RGB-D odometry of ``frame``, one per method of
        ``tracking.odometry_method`` (a list: methods suit different scenes, and the
        rendered loss picks among the guesses) and per reference of ``tracking.odometry``:

        - ``previous``: against the last frame tracked (or initialised) without failure,
          started at the constant-velocity ``guess``;
        - ``model``: against the map rendered at ``guess`` (colour, depth / silhouette where
          the silhouette > 0.9), frame-to-model, as KinectFusion's ICP;
        - ``both``: each of the two.

        Returns ``[(name, [4, 4] c2w)]`` for the odometries that converged with at least
        ``odometry_min_fitness`` matched pixels, and every odometry's matched share by name.
        Names: ``odometry`` for one method against the previous frame; otherwise
        ``odometry`` + ``:<method>`` when several methods, + ``@model`` against the map."""
        from sgtool.slam.odometry import rgbd_odometry

        tc = self.cfg.tracking
        methods = list(tc.odometry_method)
        refs = []  # (suffix, rgb, depth, c2w of the reference camera)
        if tc.odometry in ("previous", "both"):
            good = [s.index for s in self.stats if not (s.skipped or s.track_failed)]
            if good:
                j = good[-1]
                if self._odo_ref is None or self._odo_ref[0] != j:
                    self._odo_ref = (j, *self._odometry_images(self.load_frame(j)))
                cur = self._odometry_images(frame)
                refs.append(("", *cur, *self._odo_ref[1:], self.poses[j], self.odometry_camera))
        if tc.odometry in ("model", "both"):  # the map renders at the SLAM resolution
            cur = (frame.rgb.cpu().numpy(), frame.depth.cpu().numpy())
            refs.append(("@model", *cur, *self._model_view(guess), guess, self.camera))
        out, fitness = [], {}
        for suffix, rgb, depth, ref_rgb, ref_depth, ref_c2w, cam in refs:
            for m in methods:
                name = "odometry" + (f":{m}" if len(methods) > 1 else "") + suffix
                res = rgbd_odometry(
                    rgb, depth, ref_rgb, ref_depth, cam, init=np.linalg.inv(ref_c2w) @ guess,
                    depth_max_m=float(depth.max()) + 0.01, method=m,
                )  # fmt: skip
                fitness[name] = res.fitness
                if res.ok and res.fitness >= tc.odometry_min_fitness:
                    out.append((name, ref_c2w @ res.source_to_target))
        return out, fitness

    def _odometry_images(self, frame: SlamFrame) -> tuple[np.ndarray, np.ndarray]:
        """Colour [h, w, 3] and depth [h, w] of ``frame`` at the odometry resolution: the SLAM
        frame itself, or with ``tracking.odometry_downscale`` > 0 the source frame prepared
        at that scale (same crop and depth cut), cached for the current frame."""
        d = self.cfg.tracking.odometry_downscale
        if not d or d == self.cfg.data.downscale:
            return frame.rgb.cpu().numpy(), frame.depth.cpu().numpy()
        if self._odo_cur is None or self._odo_cur[0] != frame.index:
            dc = dataclasses.replace(self.cfg.data, downscale=d)
            raw = self.sequence[self.source_ids[frame.index]]
            f = prepare_frame(raw, frame.index, self.sequence.camera, dc, torch.device("cpu"))
            self._odo_cur = (frame.index, f.rgb.numpy(), f.depth.numpy())
        return self._odo_cur[1], self._odo_cur[2]

    def _model_view(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map rendered at ``c2w``: colour [H, W, 3] float32 and depth [H, W] metres
        (rendered depth / silhouette where the silhouette > 0.9, else 0)."""
        with torch.no_grad():
            means, radii, colors, opacity, _ = self.gmap.render_inputs()
            w2c = torch.from_numpy(np.linalg.inv(c2w)).float().to(self.device)
            out = render(
                means, radii, colors, opacity, None, self.camera, w2c, backend=self.backend,
                near=self.cfg.render.near,
            )  # fmt: skip
            sil = out.silhouette
            depth = torch.where(sil > 0.9, out.depth / sil.clamp_min(1e-6), 0.0)
        return out.rgb.clamp(0, 1).cpu().numpy(), depth.cpu().numpy().astype(np.float32)

    def _initialise(self, frame: SlamFrame, pose: np.ndarray) -> None:
        labels, feat = self._targets(frame)
        c2w = torch.from_numpy(pose).float().to(self.device)
        dc = self.cfg.densify
        self.gmap = gaussians_from_frame(
            frame.rgb, frame.depth, feat, self.camera, c2w, subsample=dc.subsample,
            opacity=dc.init_opacity, radius_factor=dc.radius_factor,
        )  # fmt: skip
        valid = frame.depth[frame.depth > 0]
        self.scene_radius = float(valid.max()) / 3.0
        self.initialised = True
        kf = self._keyframe_of(frame, pose)
        self.keyframes.append(kf)
        mc = self.cfg.mapping
        self.mapper.optimize(
            self.gmap, self.classifier, kf, [], mc.first_iterations, self._rng(frame.index),
            lr_means=mc.first_lr_means,
        )  # fmt: skip
        if self.cfg.prune.enabled:
            self.prune.step_post_mapping(self.gmap, self.scene_radius)

    def _map(self, frame: SlamFrame, pose: np.ndarray, rng, iterations: int) -> tuple[int, int]:
        cur = self._keyframe_of(frame, pose)
        added = removed = 0
        if self.cfg.densify.enabled:
            with torch.no_grad():
                means, radii, colors, opacity, _ = self.gmap.render_inputs()
                out = render(
                    means, radii, colors, opacity, None, self.camera, c2w_to_w2c(cur.c2w),
                    backend=self.backend, near=self.cfg.render.near,
                )  # fmt: skip
            added = self.densify.step_pre_mapping(
                self.gmap, out.silhouette, out.depth, cur.rgb, cur.depth, cur.feature_target,
                self.camera, cur.c2w,
            )  # fmt: skip
        kc = self.cfg.keyframes
        sel = select_window(
            cur.depth, cur.c2w, self.keyframes, self.camera, kc.window, kc.overlap_samples,
            kc.min_overlap, rng,
        )  # fmt: skip
        window = [self.keyframes[j] for j in sel]
        self.mapper.optimize(self.gmap, self.classifier, cur, window, iterations, rng)
        if self.cfg.prune.enabled:
            removed = self.prune.step_post_mapping(self.gmap, self.scene_radius)
        return added, removed

    def _bundle_adjust(self) -> None:
        """Call ``bundle_adjust`` (given the whole SlamConfig; it reads ``.ba``, ``.mapping``
        and ``.render``) and keep the trajectory consistent.

        The poses BA refined (keyframes and ``ba.recent_frames`` frames, the "anchors") are
        copied into ``self.poses``. Every other frame j between anchors a < j < b is moved by
        the blend of their corrections ``D = new @ old^-1``: ``D_a @ pose_j`` and
        ``D_b @ pose_j`` interpolated with weight (j - a) / (b - a) (slerp of the rotation,
        linear in the camera centre), so a correction fades in and out between anchors instead
        of jumping at each keyframe. Frames after the last anchor move with its correction,
        so the next constant-velocity guess uses the corrected motion.
        """
        try:
            from sgtool.slam.bundle_adjustment import bundle_adjust
        except ImportError as exc:
            log.warning("bundle adjustment is enabled but unavailable (%s); skipped", exc)
            return
        frames = spread(self.ba_frames, self.cfg.ba.recent_frames)
        for f in frames:  # their pose is the trajectory's (BA calls may have moved it)
            f.set_c2w(torch.from_numpy(self.poses[f.frame_index]))
        anchors = self.keyframes + frames
        old = {kf.frame_index: kf.c2w.detach().double().cpu().numpy() for kf in anchors}
        t0 = time.perf_counter()
        kwargs = {"frames": frames} if frames else {}
        bundle_adjust(
            self.gmap, self.keyframes, self.camera, self.cfg, classifier=self.classifier,
            backend=self.backend, device=self.device, **kwargs,
        )  # fmt: skip
        self.ba_seconds += time.perf_counter() - t0
        for k, v in self.gmap.params.items():
            self.gmap.params[k] = v.detach()
        new = {kf.frame_index: kf.c2w.detach().double().cpu().numpy() for kf in anchors}
        self.ba_frames = []
        self.poses = propagate_corrections(self.poses, old, new)

    def run(
        self,
        run_dir: Path | None = None,
        on_frame: Callable[[SlamPipeline, FrameStats], None] | None = None,
    ) -> None:
        """Process all remaining frames; checkpoint every ``checkpoint.every`` frames and at the
        end when ``run_dir`` is given. On KeyboardInterrupt (or an SgtoolError such as a corrupt
        frame) the state of the last completed frame is checkpointed before it propagates."""
        every = self.cfg.checkpoint.every
        while self.next_frame < len(self):
            snap = self._snapshot()
            try:
                st = self.step(self.load_frame(self.next_frame))
            except KeyboardInterrupt:
                self._restore(snap)
                if run_dir is not None:
                    self.save_checkpoint(run_dir)
                raise
            except SgtoolError:  # e.g. a corrupt frame: keep the frames done for --resume
                self._restore(snap)
                if run_dir is not None and self.next_frame > 0:
                    self.save_checkpoint(run_dir)
                raise
            if on_frame is not None:
                on_frame(self, st)
            if run_dir is not None and every and self.next_frame % every == 0:
                self.save_checkpoint(run_dir)
        if run_dir is not None:
            self.save_checkpoint(run_dir)

    # snapshots for Ctrl-C -----------------------------------------------------------------
    def _snapshot(self) -> dict[str, Any]:
        return {
            "map": self.gmap.detached(),
            "classifier": None
            if self.classifier is None
            else {k: v.detach().clone() for k, v in self.classifier.state_dict().items()},
            "n": len(self.poses),
            "kf": [(kf, kf.c2w.clone()) for kf in self.keyframes],
            "ba_frames": list(self.ba_frames),
            "track_losses": len(self.track_losses),
            "scalars": (self.initialised, self.scene_radius, self.ba_seconds, self.elapsed),
            "next": self.next_frame,
            "poses": [p.copy() for p in self.poses],
        }

    def _restore(self, s: dict[str, Any]) -> None:
        self.gmap = s["map"]
        if s["classifier"] is not None:
            self.classifier.load_state_dict(s["classifier"])
        n = s["n"]
        self.poses = s["poses"]
        del self.timestamps[n:], self.gt_poses[n:], self.stats[n:]
        self.keyframes = []
        for kf, c2w in s["kf"]:
            kf.c2w = c2w
            self.keyframes.append(kf)
        self.ba_frames = s["ba_frames"]
        del self.track_losses[s["track_losses"] :]
        self.initialised, self.scene_radius, self.ba_seconds, self.elapsed = s["scalars"]
        self.next_frame = s["next"]

    # checkpoints --------------------------------------------------------------------------
    def checkpoint_state(self) -> dict[str, Any]:
        """The checkpoint dict of :mod:`sgtool.run_folder` for the current state."""
        names = self.semantics.class_names if self.semantics.enabled else None
        colors = None
        if names and self.sequence.classes is not None and self.sequence.classes.colors:
            colors = [tuple(int(x) for x in c) for c in self.sequence.classes.colors]
        d = self.cfg.data
        c2w = np.stack(self.poses) if self.poses else np.zeros((0, 4, 4))
        return {
            "version": __version__,
            "map": self.gmap.state_dict(),
            "c2w": c2w,
            "timestamps": list(self.timestamps),
            "keyframes": [kf.frame_index for kf in self.keyframes],
            "classifier": None
            if self.classifier is None
            else {k: v.detach().cpu() for k, v in self.classifier.state_dict().items()},
            "class_names": names,
            "class_colors": colors,
            "camera": self.camera.to_dict(),
            "next_frame": self.next_frame,
            "config": self.cfg.to_dict(),
            "sequence": {
                "path": str(self.sequence.path),
                "format": self.sequence_format,
                "name": self.sequence.name,
                "start": d.start,
                "stride": d.stride,
                "downscale": d.downscale,
                "crop": d.crop,
                "max_frames": d.max_frames,
                "source_indices": self.source_ids[: len(self.poses)],
            },
            "extra": {
                "holdout": [i for i in self.holdout if i < len(self.poses)],
                "frame_stats": [vars(s).copy() for s in self.stats],
                "track_losses": list(self.track_losses),
                "gt_c2w": [None if g is None else g.copy() for g in self.gt_poses],
                "scene_radius": self.scene_radius,
                "ba_seconds": self.ba_seconds,
                "elapsed_s": self.elapsed,
                "initialised": self.initialised,
                "backend": self.backend,
                "semantics": self.cfg.semantics.source,
                "prototypes": None
                if self.semantics.prototypes is None
                else self.semantics.prototypes.cpu(),
                "rng": {"scheme": "numpy default_rng([seed, frame_index])", "seed": self.cfg.seed},
                "keyframe_c2w": [kf.c2w.detach().cpu() for kf in self.keyframes],
                "ba_frames": [f.frame_index for f in self.ba_frames],
            },
        }

    def save_checkpoint(self, run_dir: Path) -> Path:
        from sgtool.run_folder import save_checkpoint

        return save_checkpoint(Path(run_dir), self.checkpoint_state())

    def load_checkpoint(self, ck: dict[str, Any]) -> None:
        """Restore the state saved by :meth:`checkpoint_state` (keyframe images are reloaded
        from the sequence)."""
        try:
            ex = ck["extra"]
            self.gmap = GaussianMap.from_state_dict(ck["map"]).to(self.device)
            if self.classifier is not None and ck.get("classifier") is not None:
                self.classifier.load_state_dict(ck["classifier"])
            c2w = np.asarray(ck["c2w"], dtype=np.float64).reshape(-1, 4, 4)
            self.poses = [p.copy() for p in c2w]
            self.timestamps = [float(t) for t in ck["timestamps"]]
            self.gt_poses = [None if g is None else np.asarray(g) for g in ex["gt_c2w"]]
            self.stats = [FrameStats(**s) for s in ex["frame_stats"]]
            self.track_losses = [float(x) for x in ex["track_losses"]]
            self.scene_radius = float(ex["scene_radius"])
            self.ba_seconds = float(ex["ba_seconds"])
            self.elapsed = float(ex["elapsed_s"])
            self.initialised = bool(ex["initialised"])
            self.next_frame = int(ck["next_frame"])
            kf_c2w = ex.get("keyframe_c2w")
            self.keyframes = []
            for j, idx in enumerate(ck["keyframes"]):
                kf = self._keyframe_of(self.load_frame(int(idx)), self.poses[int(idx)])
                if kf_c2w is not None:
                    kf.c2w = kf_c2w[j].to(self.device).float().clone()
                self.keyframes.append(kf)
            self.ba_frames = [
                self._keyframe_of(self.load_frame(int(j)), self.poses[int(j)])
                for j in ex.get("ba_frames", [])
            ]
        except (KeyError, TypeError, ValueError) as exc:
            raise RunFolderError(
                f"checkpoint cannot be resumed ({exc}); start a fresh run"
            ) from exc
        if len(self.poses) != self.next_frame:
            raise RunFolderError(
                "checkpoint is inconsistent (poses vs next_frame); start a fresh run"
            )

    # results ----------------------------------------------------------------------------
    def estimated_c2w(self) -> np.ndarray:
        return np.stack(self.poses) if self.poses else np.zeros((0, 4, 4))

    def gt_c2w(self) -> np.ndarray | None:
        """[T, 4, 4] ground truth when every processed frame has it, else None."""
        if not self.gt_poses or any(g is None for g in self.gt_poses):
            return None
        return np.stack(self.gt_poses)

    def feature_target_of(self, labels: torch.Tensor) -> torch.Tensor:
        return feature_targets(labels, self.semantics.prototypes)


def spread(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced, the last one always included (order kept)."""
    if n <= 0 or not items:
        return []
    if len(items) <= n:
        return list(items)
    last = len(items) - 1
    picks = sorted({last - round(k * last / n) for k in range(n)})
    return [items[i] for i in picks]


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """[4, 4] pose between ``a`` (w = 0) and ``b`` (w = 1): rotation slerp, centre linear."""
    qa, qb = (matrix_to_quaternion(torch.from_numpy(p[:3, :3])) for p in (a, b))
    dot = float((qa * qb).sum())
    if dot < 0:
        qb, dot = -qb, -dot
    theta = math.acos(min(1.0, dot))
    if theta < 1e-9:
        q = qa
    else:
        q = (math.sin((1 - w) * theta) * qa + math.sin(w * theta) * qb) / math.sin(theta)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(q / q.norm()).numpy()
    out[:3, 3] = (1 - w) * a[:3, 3] + w * b[:3, 3]
    return out


def propagate_corrections(
    poses: list[np.ndarray], old: dict[int, np.ndarray], new: dict[int, np.ndarray]
) -> list[np.ndarray]:
    """The trajectory after bundle adjustment moved some poses (see ``_bundle_adjust``).

    Args:
        poses: [4, 4] c2w per processed frame, before BA.
        old, new: frame index -> [4, 4] c2w of the anchors (keyframes and BA frames) before
            and after BA; anchors BA did not move have ``old == new``.

    Returns:
        new list: moved anchors at their new pose; frame j between anchors a < j < b at the blend
        of ``D_a @ pose_j`` and ``D_b @ pose_j`` (``D = new @ old^-1``) with weight
        (j - a) / (b - a); frames after the last anchor at ``D_last @ pose_j``; frames before
        the first anchor and between two unmoved anchors unchanged.
    """
    out = [p.copy() for p in poses]
    if not old:
        return out
    idx = sorted(old)
    delta = {k: new[k] @ np.linalg.inv(old[k]) for k in idx if not np.array_equal(old[k], new[k])}
    for k in delta:  # an unmoved anchor keeps its exact pose (keyframe copies are float32)
        if k < len(out):
            out[k] = new[k].copy()
    for a, b in zip(idx, idx[1:] + [None], strict=True):
        stop = len(out) if b is None else min(b, len(out))
        if a not in delta and (b is None or b not in delta):
            continue
        da = delta.get(a, np.eye(4))
        db = delta.get(b, np.eye(4)) if b is not None else da
        for j in range(a + 1, stop):
            ca = da @ poses[j]
            out[j] = ca if b is None else _blend(ca, db @ poses[j], (j - a) / (b - a))
    return out
