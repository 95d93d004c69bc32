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

State: everything ``step`` changes is one :class:`~sgtool.slam.state.SlamState`
(``self.state``; its fields are also attributes of the pipeline: ``pipe.poses``, ``pipe.gmap``
...), which is what checkpoints save (:meth:`SlamPipeline.checkpoint`) and what the loop
snapshots before each frame.

Determinism: every random choice uses ``numpy.random.default_rng([seed, i])``, so a run
resumed from a checkpoint repeats the uninterrupted run exactly on CPU.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgtool import __version__
from sgtool.config import SlamConfig
from sgtool.data.types import Sequence
from sgtool.device import resolve_device
from sgtool.errors import DataError, RunFolderError, SgtoolError
from sgtool.geometry.se3 import c2w_to_w2c
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame
from sgtool.render import Renderer
from sgtool.run_folder import RESUME_KEYS, Checkpoint
from sgtool.semantics import make_source
from sgtool.semantics.prototypes import feature_targets
from sgtool.slam.frames import SlamFrame, check_opened, prepare_frame
from sgtool.slam.keyframes import Keyframe, select_window
from sgtool.slam.mapper import Mapper
from sgtool.slam.odometry_noise import odometry_noise
from sgtool.slam.prefetch import OdometryKey, Prefetcher
from sgtool.slam.state import FrameStats, SlamState
from sgtool.slam.timing import PhaseTimer
from sgtool.slam.tracker import Tracker
from sgtool.slam.trajectory import propagate_corrections, spread

__all__ = ["FrameStats", "SlamPipeline", "propagate_corrections", "resolve_device", "spread"]

log = logging.getLogger(__name__)

#: a frame with less than this fraction of valid-depth pixels is skipped
MIN_VALID_FRACTION = 0.01


class SlamPipeline:
    """Semantic Gaussian SLAM over one sequence (see the module docstring).

    Args:
        config: resolved :class:`~sgtool.config.SlamConfig`.
        sequence: any :class:`~sgtool.data.types.Sequence` at the SLAM resolution and
            selection: :func:`~sgtool.slam.frames.open_slam_sequence` (a ConfigError names
            the mismatch otherwise).
        sequence_format: recorded in the checkpoint ("replica", "tum", ...).
    """

    def __init__(
        self,
        config: SlamConfig,
        sequence: Sequence,
        sequence_format: str = "",
        profile: bool = False,
    ):
        self.cfg = config
        self.sequence = sequence
        self.sequence_format = sequence_format or getattr(sequence, "format_name", "")
        self.device = resolve_device(config.device)
        d = config.data
        check_opened(sequence, d)
        n = min(len(sequence), d.max_frames) if d.max_frames else len(sequence)
        if n == 0:
            raise DataError(
                f"{sequence.path}: no frames selected (start={d.start}, stride={d.stride})"
            )
        # processed frame i is sequence frame i, raw frame start + i * stride
        self.source_ids = [d.start + i * d.stride for i in range(n)]
        self.camera = sequence.camera
        # data.prefetch: the read-ahead thread while run() runs (sgtool/slam/prefetch.py); set
        # before anything reads a frame (--semantics net calibrates on frame 0 below)
        self._prefetch: Prefetcher | None = None
        self.renderer = Renderer.from_config(config.render, self.device)
        self.semantics = make_source(
            config.semantics.source, sequence.class_names, config.semantics.num_features,
            config.seed, self.device, str(sequence.path), config.semantics.seg_model,
            config.semantics.backbone_weights, config.semantics.net_min_confidence,
            config.semantics.net_border_px,
        )  # fmt: skip
        # per-phase seconds (metrics.json timing_s); --profile synchronises CUDA per phase
        self.timer = PhaseTimer(sync=profile and self.device.type == "cuda")
        self.tracker = Tracker(config.tracking, self.camera, self.renderer, self.timer)
        self.mapper = Mapper(config.mapping, self.camera, self.renderer, self.timer)
        self.densify = config.densify.strategy()
        self.prune = config.prune.strategy()
        if self.semantics.needs_calibration:  # --semantics net: the embedding scale
            first = self.load_frame(0)
            self.semantics.calibrate(first.rgb, first.depth, first.index)
        self.state = SlamState(
            gmap=GaussianMap.empty(config.semantics.num_features, self.device),
            classifier=self.semantics.make_classifier(config.semantics.classifier_init_scale),
        )
        if config.loop.enabled:  # loop closure and relocalisation (sgtool/slam/loop/)
            from sgtool.slam.loop.closer import LoopCloser

            kf = -(-n // config.keyframes.every)
            self.state.loop = LoopCloser(config.loop, self.camera, self.timer, kf, config.seed)
        self._odo_ref: tuple[int, np.ndarray, np.ndarray] | None = None  # odometry reference
        self._odo_cur: tuple[int, np.ndarray, np.ndarray] | None = None  # odometry-size frame
        # odometry images at tracking.odometry_downscale: a dataset on disk is reopened at that
        # scale (the same frames resized from the source); an in-memory sequence (opened at
        # scale 1) has its own frames resized (_resized_source_frame)
        self._odo_sequence: Sequence | None = None
        self.odometry_camera = self.camera  # intrinsics of the odometry images
        od = config.tracking.odometry_downscale
        if od and od != d.downscale:
            if Path(sequence.path).is_dir():
                from sgtool.slam.frames import open_slam_sequence

                fmt = self.sequence_format or None
                dc = dataclasses.replace(d, downscale=od)
                self._odo_sequence = open_slam_sequence(sequence.path, fmt, dc)
                self.odometry_camera = self._odo_sequence.camera
            else:
                self.odometry_camera = sequence.camera.scaled(od)

    @property
    def backend(self) -> str:
        """The resolved render backend name."""
        return self.renderer.backend

    # frames -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.source_ids)

    def load_frame(self, i: int) -> SlamFrame:
        """Processed frame ``i`` at the SLAM resolution on the SLAM device."""
        return self._read(self._read_frame, i)

    def _read_frame(self, i: int) -> SlamFrame:
        return prepare_frame(self.sequence[i], i, self.device, self.cfg.data.depth_max_m)

    def _read(self, fn: Callable[[int], Any], i: int) -> Any:
        """``fn(i)``, a read of the sequence: on the read-ahead thread while it runs, so a
        reader is never used from two threads at once."""
        return fn(i) if self._prefetch is None else self._prefetch.call(fn, i)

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
        """Constant-velocity guess for frame i from the poses of frames i-1 and i-2 (with loop
        closure: after a lost frame the last good pose, after a relocalised one its pose)."""
        if i == 0 or not self.poses:
            return np.eye(4)
        prev = self.poses[i - 1]
        last = self.stats[i - 1] if len(self.stats) >= i else None
        if last is not None and last.lost:
            j = self._last_good()
            return (prev if j is None else self.poses[j]).copy()
        if last is not None and last.relocalised:  # the motion of the last good pair before
            return prev @ self._velocity_before(i - 1)  # the loss (identity if none)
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
            st.added, st.optimised = len(self.gmap), self.mapper.last_subset_size
            st.mapped = st.keyframe = True
        else:
            ref = float(np.median(self.track_losses[-10:])) if len(self.track_losses) >= 3 else None
            guesses = [("velocity", torch.from_numpy(guess))]
            fitness: dict[str, float] = {}  # odometry guess name -> matched share
            if self.cfg.tracking.odometry != "off":
                with self.timer("odometry"):
                    odo, fitness = self._odometry_guesses(frame, guess)
                guesses += [(name, torch.from_numpy(c2w)) for name, c2w in odo]
            tc = self.cfg.tracking
            noise = odometry_noise(self.cfg.seed, i, tc.odometry_noise_m, tc.odometry_noise_deg)
            if noise is not None:  # tests / benchmarks only: reproducible drift
                guesses = [(name, g @ torch.from_numpy(noise)) for name, g in guesses]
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
        if self.loop is not None and (st.skipped or st.track_failed):  # lost; relocalised?
            pose = self.loop.on_lost(self, frame, st, pose)
        if (
            self.cfg.tracking.odometry in ("previous", "both") and not bad and _good(st)
            and self._becomes_reference(self._odometry_reference(), i)
        ):  # fmt: skip
            self._odo_ref = (i, *self._odometry_images(frame))
        self.poses.append(pose)
        self.timestamps.append(frame.timestamp)
        self.gt_poses.append(frame.gt_c2w)
        self._speculate_odometry(i, st)  # frame i+1's odometry, in the background while i maps

        if not bad and not st.mapped and not st.held_out and not st.track_failed:
            if i % self.cfg.mapping.every == 0:
                iterations = self.cfg.mapping.iterations_for(i % self.cfg.keyframes.every == 0)
                st.added, st.removed = self._map(frame, pose, rng, iterations)
                st.optimised = self.mapper.last_subset_size
                st.mapped = True
            if i % self.cfg.keyframes.every == 0:
                with self.timer("keyframes"):
                    self.keyframes.append(self._keyframe_of(frame, pose))
                st.keyframe = True
        self.gmap.anchor_new(i)  # this frame's new Gaussians (before a loop moves them)
        bc = self.cfg.ba
        if self.loop is not None and (st.keyframe or i == len(self) - 1):
            done = self.loop.corrections
            before = [kf.c2w.clone() for kf in self.keyframes]
            if st.keyframe:
                self.loop.on_keyframe(self, frame)
            if i == len(self) - 1:
                self.loop.finish(self)
            if bc.enabled and bc.after_loop and self.loop.corrections > done:
                with self.timer("ba"):  # BA over the keyframes the loop correction moved
                    st.ba = "after loop: " + self._bundle_adjust(moved_since=before)
        if (
            bc.enabled and bc.recent_frames > 0 and not bad and not st.keyframe
            and not st.held_out and not st.track_failed
        ):  # fmt: skip
            with self.timer("keyframes"):
                self.ba_frames.append(self._keyframe_of(frame, pose))
        due = i % bc.every == 0 or (bc.final and i == len(self) - 1)
        if bc.enabled and i > 0 and due and len(self.keyframes) > 1:
            with self.timer("ba"):
                st.ba = "; ".join(filter(None, [st.ba, self._bundle_adjust()]))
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
          started at the constant-velocity ``guess``; with ``odometry_reference_every`` = K
          > 1 against the reference frame of :meth:`_odometry_reference` (a good frame kept
          for at least K frames) and, when that odometry is rejected, against the last good
          frame (name ``...@last``);
        - ``model``: against the map rendered at ``guess`` (colour, depth / silhouette where
          the silhouette > 0.9), frame-to-model, as KinectFusion's ICP;
        - ``both``: each of the two.

        Returns ``[(name, [4, 4] c2w)]`` for the odometries that converged with at least
        ``odometry_min_fitness`` matched pixels, and every odometry's matched share by name.
        Names: ``odometry`` for one method against the previous frame; otherwise
        ``odometry`` + ``:<method>`` when several methods, + ``@model`` against the map."""
        tc = self.cfg.tracking
        methods = list(tc.odometry_method)
        refs = []  # (suffix, rgb, depth, c2w of the reference camera)
        last = None  # the last good frame, when the reference is an older one
        if tc.odometry in ("previous", "both"):
            j = self._odometry_reference()
            if j is not None:
                if self._odo_ref is None or self._odo_ref[0] != j:
                    self._odo_ref = (j, *self._odometry_images(self.load_frame(j)))
                cur = self._odometry_images(frame)
                refs.append(("", *cur, *self._odo_ref[1:], self.poses[j], self.odometry_camera))
                if self._last_good() != j:
                    last = self._last_good()
        if tc.odometry in ("model", "both"):  # the map renders at the SLAM resolution
            cur = (frame.rgb.cpu().numpy(), frame.depth.cpu().numpy())
            refs.append(("@model", *cur, *self._model_view(guess), guess, self.camera))
        out, fitness = [], {}
        for suffix, rgb, depth, ref_rgb, ref_depth, ref_c2w, cam in refs:
            for m in methods:
                name = "odometry" + (f":{m}" if len(methods) > 1 else "") + suffix
                init = np.linalg.inv(ref_c2w) @ guess
                ahead = None  # the read-ahead's odometry, when it had these very inputs
                if suffix == "" and self._prefetch is not None:
                    ahead = self._prefetch.take(OdometryKey.of(frame.index, j, m, init))
                res = ahead.result() if ahead is not None else _odometry(
                    rgb, depth, ref_rgb, ref_depth, cam, init, m
                )  # fmt: skip
                fitness[name] = res.fitness
                if res.ok and res.fitness >= tc.odometry_min_fitness:
                    out.append((name, ref_c2w @ res.source_to_target))
                elif suffix == "" and last is not None:  # retry against the last good frame
                    last_rgb, last_depth = self._odometry_images(self.load_frame(last))
                    res = _odometry(
                        rgb, depth, last_rgb, last_depth, cam,
                        np.linalg.inv(self.poses[last]) @ guess, m,
                    )  # fmt: skip
                    fitness[name + "@last"] = res.fitness
                    if res.ok and res.fitness >= tc.odometry_min_fitness:
                        out.append((name + "@last", self.poses[last] @ res.source_to_target))
        return out, fitness

    def _velocity_before(self, i: int) -> np.ndarray:
        """Relative motion ``c2w_{a-1}^-1 c2w_a`` of the last two consecutive good frames
        before frame ``i`` (identity when there are none or constant velocity is off)."""
        if self.cfg.tracking.constant_velocity:
            for a in range(i - 1, 0, -1):
                if _good(self.stats[a]) and _good(self.stats[a - 1]):
                    return np.linalg.inv(self.poses[a - 1]) @ self.poses[a]
        return np.eye(4)

    def _last_good(self) -> int | None:
        """Index of the last frame tracked (or initialised) without failure, None if none."""
        for s in reversed(self.stats):
            if _good(s):
                return s.index
        return None

    def _odometry_reference(self) -> int | None:
        """The frame the next frame's ``previous`` odometry is taken against: frame by frame
        over the good frames, a good frame becomes the reference once it is at least
        ``tracking.odometry_reference_every`` frames after the current one (1: the last good
        frame). Derived from ``stats`` alone, so a resumed run picks the same frames."""
        ref = None
        for s in self.stats:
            if _good(s) and self._becomes_reference(ref, s.index):
                ref = s.index
        return ref

    def _becomes_reference(self, ref: int | None, i: int) -> bool:
        """Whether good frame ``i`` replaces the odometry reference ``ref``."""
        return ref is None or i - ref >= self.cfg.tracking.odometry_reference_every

    def _odometry_images(self, frame: SlamFrame) -> tuple[np.ndarray, np.ndarray]:
        """Colour [h, w, 3] and depth [h, w] of ``frame`` at the odometry resolution: the SLAM
        frame itself, or with ``tracking.odometry_downscale`` > 0 the source frame prepared
        at that scale (same crop and depth cut), cached for the current frame."""
        d = self.cfg.tracking.odometry_downscale
        if not d or d == self.cfg.data.downscale:
            return frame.rgb.cpu().numpy(), frame.depth.cpu().numpy()
        if self._odo_cur is None or self._odo_cur[0] != frame.index:
            ahead = None if self._prefetch is None else self._prefetch.take(
                ("odometry_images", frame.index)
            )  # fmt: skip
            if ahead is not None:
                rgb, depth = ahead.result()
            else:
                rgb, depth = self._read(self._read_odometry_images, frame.index)
            self._odo_cur = (frame.index, rgb, depth)
        return self._odo_cur[1], self._odo_cur[2]

    def _read_odometry_images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i`` at ``tracking.odometry_downscale``: colour [h, w, 3], depth [h, w]."""
        if self._odo_sequence is not None:
            raw = self._odo_sequence[i]
        else:  # an in-memory sequence (opened at scale 1): resize its own frames
            raw = self._resized_source_frame(i)
        f = prepare_frame(raw, i, "cpu", self.cfg.data.depth_max_m)
        return f.rgb.numpy(), f.depth.numpy()

    def _resized_source_frame(self, i: int):
        """Frame ``i`` of an in-memory sequence resized to :attr:`odometry_camera` with the
        data layer's resize rules (colour area, depth block mean); labels dropped."""
        from sgtool.data.resize import area_resize, downscale_depth

        cam = self.odometry_camera
        fr = self.sequence[i]
        return dataclasses.replace(
            fr,
            rgb=area_resize(fr.rgb, cam.width, cam.height),
            depth_m=downscale_depth(fr.depth_m, cam.width, cam.height),
            labels=None,
            eval_labels=None,
        )

    def _model_view(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map rendered at ``c2w``: colour [H, W, 3] float32 and depth [H, W] metres
        (rendered depth / silhouette where the silhouette > 0.9, else 0)."""
        with torch.no_grad():
            w2c = torch.from_numpy(np.linalg.inv(c2w)).float().to(self.device)
            out = self.renderer.render_map(self.gmap, self.camera, w2c, features=False)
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
            with self.timer("prune"):
                self.prune.step_post_mapping(self.gmap, self.scene_radius)

    def _map(self, frame: SlamFrame, pose: np.ndarray, rng, iterations: int) -> tuple[int, int]:
        tm = self.timer
        with tm("keyframes"):
            cur = self._keyframe_of(frame, pose)
        added = removed = 0
        if self.cfg.densify.enabled:
            with tm("densify"):
                with torch.no_grad():
                    out = self.renderer.render_map(
                        self.gmap, self.camera, c2w_to_w2c(cur.c2w), features=False
                    )
                added = self.densify.step_pre_mapping(
                    self.gmap, out.silhouette, out.depth, cur.rgb, cur.depth, cur.feature_target,
                    self.camera, cur.c2w,
                )  # fmt: skip
        kc = self.cfg.keyframes
        with tm("keyframes"):
            sel = select_window(
                cur.depth, cur.c2w, self.keyframes, self.camera, kc.window, kc.overlap_samples,
                kc.min_overlap, rng,
            )  # fmt: skip
        window = [self.keyframes[j] for j in sel]
        self.mapper.optimize(self.gmap, self.classifier, cur, window, iterations, rng)
        if self.cfg.prune.enabled:
            with tm("prune"):
                removed = self.prune.step_post_mapping(self.gmap, self.scene_radius)
        return added, removed

    def _bundle_adjust(self, moved_since: list[torch.Tensor] | None = None) -> str:
        """Call ``bundle_adjust`` (with ``ba``, ``mapping`` and the renderer) and keep the
        trajectory consistent.

        The poses BA refined (keyframes and ``ba.recent_frames`` frames, the "anchors") are
        copied into ``self.poses``. Every other frame j between anchors a < j < b is moved by
        the blend of their corrections ``D = new @ old^-1``: ``D_a @ pose_j`` and
        ``D_b @ pose_j`` interpolated with weight (j - a) / (b - a) (slerp of the rotation,
        linear in the camera centre), so a correction fades in and out between anchors instead
        of jumping at each keyframe. Frames after the last anchor move with its correction,
        so the next constant-velocity guess uses the corrected motion. Returns the call's
        outcome for frames.jsonl (``FrameStats.ba``: accepted / reverted / skipped and why).

        With ``moved_since`` (the keyframes' c2w before a loop correction) the window is the
        keyframes the correction moved (at most ``ba.window``, the most moved), after the
        newest keyframe before them that it left in place (the gauge), if any.
        """
        try:
            from sgtool.slam.bundle_adjustment import bundle_adjust
        except ImportError as exc:
            log.warning("bundle adjustment is enabled but unavailable (%s); skipped", exc)
            return f"skipped: unavailable ({exc})"
        frames, window, given = [], self.keyframes, {}
        if moved_since is None:
            frames = spread(self.ba_frames, self.cfg.ba.recent_frames)
        else:  # exactly these keyframes (no co-visible selection)
            window, given = (
                _loop_window(self.keyframes, moved_since, self.cfg.ba.window),
                {"select": False},
            )
            if len(window) < 2:
                return "skipped: the loop correction moved no keyframe"
        for f in frames:  # their pose is the trajectory's (BA calls may have moved it)
            f.set_c2w(torch.from_numpy(self.poses[f.frame_index]))
        anchors = self.keyframes + frames
        old = {kf.frame_index: kf.c2w.detach().double().cpu().numpy() for kf in anchors}
        t0 = time.perf_counter()
        stats = bundle_adjust(
            self.gmap, window, self.camera, self.cfg.ba, self.cfg.mapping, self.renderer,
            classifier=self.classifier, frames=frames or None, **given,
        )  # fmt: skip
        self.ba_seconds += time.perf_counter() - t0
        for k, v in self.gmap.params.items():
            self.gmap.params[k] = v.detach()
        new = {kf.frame_index: kf.c2w.detach().double().cpu().numpy() for kf in anchors}
        if moved_since is None:
            self.ba_frames = []
        before = self.poses
        self.poses = propagate_corrections(self.poses, old, new)
        if self.cfg.ba.move_map and stats.get("poses_moved") and not stats.get("map_changed"):
            from sgtool.slam.loop.correction import frame_corrections, move_gaussians

            stats["gaussians_moved"] = move_gaussians(
                self.gmap, frame_corrections(before, self.poses)
            )
        return _ba_outcome(stats)

    def run(
        self,
        run_dir: Path | None = None,
        on_frame: Callable[[SlamPipeline, FrameStats], None] | None = None,
    ) -> None:
        """Process all remaining frames; checkpoint every ``checkpoint.every`` frames and at the
        end when ``run_dir`` is given. On KeyboardInterrupt (or an SgtoolError such as a corrupt
        frame) the state of the last completed frame is checkpointed before it propagates.

        With ``data.prefetch`` the next frame is read (and its odometry run) on a background
        thread while the current one is processed (:mod:`sgtool.slam.prefetch`): the same
        results, byte for byte, and the same errors on the same frames."""
        if self.cfg.data.prefetch and self.next_frame < len(self):
            self._prefetch = Prefetcher()
        try:
            self._run(run_dir, on_frame)
        finally:
            if self._prefetch is not None:
                self._prefetch.close()
                self._prefetch = None

    def _run(self, run_dir: Path | None, on_frame) -> None:
        every = self.cfg.checkpoint.every
        while self.next_frame < len(self):
            t0 = time.perf_counter()
            snap = self.state.snapshot()
            timing_snap = self.timer.state()
            self.elapsed += time.perf_counter() - t0  # phase "other"
            try:
                t0 = time.perf_counter()
                frame = self._take_frame(self.next_frame)
                self._add_io(time.perf_counter() - t0)
                st = self.step(frame)
            except KeyboardInterrupt:
                self.state.restore(snap)
                self.timer.load(timing_snap)
                if run_dir is not None:
                    self.save_checkpoint(run_dir)
                raise
            except SgtoolError:  # e.g. a corrupt frame: keep the frames done for --resume
                self.state.restore(snap)
                self.timer.load(timing_snap)
                if run_dir is not None and self.next_frame > 0:
                    self.save_checkpoint(run_dir)
                raise
            if on_frame is not None:
                on_frame(self, st)
            if run_dir is not None and every and self.next_frame % every == 0:
                self.save_checkpoint(run_dir)
        if run_dir is not None:
            self.save_checkpoint(run_dir)

    def _take_frame(self, i: int) -> SlamFrame:
        """Frame ``i`` (read ahead when prefetching) and, when prefetching, frame i+1's read
        queued on the read-ahead thread."""
        pf = self._prefetch
        if pf is None:
            return self.load_frame(i)
        pf.discard_where(lambda key: isinstance(key, OdometryKey) and key.frame < i)  # unused
        ahead = pf.take(("frame", i))
        frame = ahead.result() if ahead is not None else self.load_frame(i)
        if i + 1 < len(self):
            pf.submit(("frame", i + 1), self._read_frame, i + 1)
            if self.cfg.tracking.odometry in ("previous", "both") and self._odometry_resized:
                pf.submit(("odometry_images", i + 1), self._read_odometry_images, i + 1)
        return frame

    @property
    def _odometry_resized(self) -> bool:
        """Whether the odometry images are read at their own size (not the SLAM frame's)."""
        d = self.cfg.tracking.odometry_downscale
        return bool(d) and d != self.cfg.data.downscale

    def _speculate_odometry(self, i: int, st: FrameStats) -> None:
        """When prefetching: queue frame i+1's ``previous`` odometry against the reference
        and from the initial guess the loop will use if no pose moves before frame i+1
        (frame i's ``st`` counted as done); :meth:`_odometry_guesses` takes the result only
        when its own inputs match (:class:`~sgtool.slam.prefetch.OdometryKey`)."""
        tc, pf = self.cfg.tracking, self._prefetch
        if pf is None or tc.odometry not in ("previous", "both") or i + 1 >= len(self):
            return
        images = pf.peek(("odometry_images", i + 1) if self._odometry_resized else ("frame", i + 1))
        if images is None:
            return
        self.stats.append(st)  # the state frame i+1 starts from, as far as frame i decides it
        try:
            j, guess = self._odometry_reference(), self.guess_pose(i + 1)
        finally:
            self.stats.pop()
        if j is None or self._odo_ref is None or self._odo_ref[0] != j:
            return
        init = np.linalg.inv(self.poses[j]) @ guess
        for m in tc.odometry_method:
            pf.submit(
                OdometryKey.of(i + 1, j, m, init), _odometry_job, images, *self._odo_ref[1:],
                self.odometry_camera, init, m,
            )  # fmt: skip

    def _add_io(self, seconds: float) -> None:
        """Reading frames and writing checkpoints count in ``seconds`` (phase ``io``)."""
        self.timer.add("io", seconds)
        self.elapsed += seconds

    def timing(self) -> dict[str, float]:
        """Seconds per phase (:data:`sgtool.slam.timing.PHASES`), adding up to ``elapsed``."""
        return self.timer.table(self.elapsed)

    # checkpoints --------------------------------------------------------------------------
    def checkpoint(self) -> Checkpoint:
        """The :class:`~sgtool.run_folder.Checkpoint` of the current state."""
        st = self.state
        names = self.semantics.class_names if self.semantics.enabled else None
        colors = None
        if names and self.sequence.classes is not None and self.sequence.classes.colors:
            colors = [tuple(int(x) for x in c) for c in self.sequence.classes.colors]
        d = self.cfg.data
        c2w = np.stack(st.poses) if st.poses else np.zeros((0, 4, 4))
        clf = st.classifier
        return Checkpoint(
            version=__version__,
            map=st.gmap.state_dict(),
            c2w=c2w,
            timestamps=list(st.timestamps),
            keyframes=[kf.frame_index for kf in st.keyframes],
            classifier=None
            if clf is None
            else {k: v.detach().cpu() for k, v in clf.state_dict().items()},
            class_names=names,
            class_colors=colors,
            camera=self.camera.to_dict(),
            next_frame=st.next_frame,
            config=self.cfg.to_dict(),
            sequence={
                "path": str(self.sequence.path),
                "format": self.sequence_format,
                "name": self.sequence.name,
                "start": d.start,
                "stride": d.stride,
                "downscale": d.downscale,
                "crop": d.crop,
                "max_frames": d.max_frames,
                "source_indices": self.source_ids[: len(st.poses)],
            },
            extra=st.record(
                self.holdout,
                self.renderer.backend,
                self.cfg.semantics.source,
                self.semantics.prototypes,
                self.cfg.seed,
                self.timer.state(),
            ),  # fmt: skip
        )

    def checkpoint_state(self) -> dict[str, Any]:
        """The checkpoint dict of :mod:`sgtool.run_folder` for the current state."""
        return self.checkpoint().to_dict()

    def save_checkpoint(self, run_dir: Path) -> Path:
        from sgtool.run_folder import save_checkpoint

        t0 = time.perf_counter()
        path = save_checkpoint(Path(run_dir), self.checkpoint())
        self._add_io(time.perf_counter() - t0)
        return path

    def load_checkpoint(self, ck: Checkpoint | dict[str, Any]) -> None:
        """Restore the state saved by :meth:`checkpoint` (a :class:`Checkpoint` or its dict;
        keyframe images are reloaded from the sequence)."""
        st = self.state
        try:
            if not isinstance(ck, Checkpoint):
                ck = Checkpoint.from_dict(ck, require=RESUME_KEYS)
            rec = ck.extra
            st.gmap = GaussianMap.from_state_dict(ck.map).to(self.device)
            if st.classifier is not None and ck.classifier is not None:
                st.classifier.load_state_dict(ck.classifier)
            st.restore_record(rec, ck.c2w, ck.timestamps)
            self.timer.load(rec.timing_s)
            st.next_frame = ck.next_frame
            st.keyframes = []
            for j, idx in enumerate(ck.keyframes):
                kf = self._keyframe_of(self.load_frame(idx), st.poses[idx])
                if rec.keyframe_c2w is not None:
                    kf.c2w = rec.keyframe_c2w[j].to(self.device).float().clone()
                st.keyframes.append(kf)
            st.ba_frames = [
                self._keyframe_of(self.load_frame(j), st.poses[j]) for j in rec.ba_frames
            ]
            if st.loop is not None and rec.loop is not None:
                st.loop.load_state_dict(rec.loop)
        except (KeyError, TypeError, ValueError) as exc:
            raise RunFolderError(
                f"checkpoint cannot be resumed ({exc}); start a fresh run"
            ) from exc
        if len(st.poses) != st.next_frame:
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


def _odometry_job(images, ref_rgb, ref_depth, camera, init: np.ndarray, method: str):
    """The ``previous`` odometry of :meth:`SlamPipeline._odometry_guesses` on the read-ahead
    thread; ``images`` is the future of the frame's odometry images (or of its SLAM frame)."""
    got = images.result()
    rgb, depth = (
        (got.rgb.cpu().numpy(), got.depth.cpu().numpy()) if isinstance(got, SlamFrame) else got
    )
    return _odometry(rgb, depth, ref_rgb, ref_depth, camera, init, method)


def _odometry(rgb, depth, ref_rgb, ref_depth, camera, init: np.ndarray, method: str):
    """Open3D RGB-D odometry of ``rgb``/``depth`` against the reference (one call for the
    main loop and the read-ahead, so both see the same depth cut-off)."""
    from sgtool.slam.odometry import rgbd_odometry

    return rgbd_odometry(
        rgb, depth, ref_rgb, ref_depth, camera, init=init,
        depth_max_m=float(depth.max()) + 0.01, method=method,
    )  # fmt: skip


def _good(s: FrameStats) -> bool:
    """Frame tracked (or initialised, or relocalised) without failure: a pose to go on from."""
    return not s.skipped and (not s.track_failed or s.relocalised)


def _state_attribute(name: str) -> property:
    return property(
        lambda self: getattr(self.state, name),
        lambda self, value: setattr(self.state, name, value),
        doc=f"``self.state.{name}`` (:class:`~sgtool.slam.state.SlamState`).",
    )


for _f in fields(SlamState):  # pipe.poses, pipe.gmap, ... read and write pipe.state
    setattr(SlamPipeline, _f.name, _state_attribute(_f.name))


def _loop_window(keyframes: list, before: list[torch.Tensor], size: int) -> list:
    """BA window after a loop correction: the keyframes whose c2w differs from ``before``
    (the ``size`` - 1 most moved, oldest first), after the newest unmoved keyframe older than
    all of them (the gauge; none when the correction moved the first keyframe)."""
    shift = {
        k: float((kf.c2w[:3, 3] - b[:3, 3]).norm())
        for k, (kf, b) in enumerate(zip(keyframes, before, strict=False))
        if not torch.equal(kf.c2w, b)
    }
    if not shift:
        return []
    picked = sorted(sorted(shift, key=lambda k: (-shift[k], k))[: max(size - 1, 1)])
    gauge = [k for k in range(picked[0]) if k not in shift][-1:]
    return [keyframes[k] for k in gauge + picked]


def _ba_outcome(stats: dict[str, Any]) -> str:
    """``FrameStats.ba`` of a BA call: "accepted: ...", "reverted: ..." or "skipped: ..." with
    the reason ``bundle_adjust`` gives (held-out residual and inlier share before -> after)."""
    if stats.get("skipped"):
        return f"skipped: {stats['skipped']}"
    reason = str(stats.get("reason", ""))
    if stats.get("reverted"):
        return f"reverted: {reason}"
    return reason if reason.startswith("accepted") else f"accepted: {reason}".rstrip(": ")
