"""The evaluation protocol of ``sgtool eval``: a run folder against its sequence.

Three frame sets, each rendered from the run's final map:

- ``tracked``: every ``every``-th processed frame (held-out and skipped frames excluded),
  rendered at its *estimated* pose (what SplaTAM / SemGauss-SLAM evaluate);
- ``holdout``: frames kept out of keyframes and mapping (``sgtool slam --set
  eval.holdout_every=K``; indices in ``run.record.holdout``, the checkpoint's
  ``extra["holdout"]``), rendered at their *ground-truth* pose moved into the estimate's
  world frame;
- ``novel``: the extra views of ``sgtool synth --novel N`` (``SEQ/novel``), likewise at their
  ground-truth poses aligned to the estimate.

Per frame: PSNR and SSIM over pixels with ground-truth depth; the authors' protocol (colour
zeroed where the ground truth has no depth in both images, then PSNR / MS-SSIM / LPIPS over the
whole image); depth L1 (cm) over pixels with ground-truth depth; semantic confusion with
ground-truth labels (void where there is no depth); ``coverage``, the percent of those pixels
the map covers (rendered silhouette >= 0.5), and ``miou_covered``, the mIoU over covered pixels
only (what the map claims to know, apart from what it never saw). See docs/metrics.md.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sgtool.eval.views import (
    cameras_match,
    class_palette,
    load_frame,
    open_run_sequence,
    render_view,
    run_renderer,
)
from sgtool.metrics.image import (
    depth_l1_cm,
    load_lpips,
    lpips,
    ms_ssim,
    ms_ssim_levels,
    psnr,
    ssim,
)
from sgtool.metrics.semantic import ConfusionMatrix, PerFrameMIoU
from sgtool.metrics.trajectory import ate, ate_errors, rpe
from sgtool.run_folder import Run, json_safe, load_run

if TYPE_CHECKING:
    from sgtool.config import DataConfig

log = logging.getLogger(__name__)

LPIPS_ENV = "SGTOOL_LPIPS_WEIGHTS"
NO_LPIPS = "n/a (no LPIPS weights)"
IMAGE_KEYS = ("psnr_db", "ssim", "psnr_paper_db", "ms_ssim", "lpips", "depth_l1_cm")
SETS = {"tracked": "", "holdout": "holdout_", "novel": "novel_"}
#: a pixel is "covered" by the map where the rendered silhouette reaches this (the mapper's
#: own test: below 0.5 it adds Gaussians, i.e. treats the pixel as not yet mapped)
COVERED_SILHOUETTE = 0.5


@dataclass
class Sample:
    """Images kept for the report grid (H x W at the SLAM resolution)."""

    kind: str
    index: int
    gt_rgb: np.ndarray
    rgb: np.ndarray
    depth_err_cm: np.ndarray  # NaN where the ground truth has no depth
    gt_labels: np.ndarray | None
    labels: np.ndarray | None


@dataclass
class EvalResult:
    """What :func:`evaluate_run` found. ``metrics`` is what goes into metrics.json."""

    metrics: dict[str, Any]
    per_frame: dict[str, Any]
    samples: list[Sample] = field(default_factory=list)
    class_names: list[str] | None = None
    palette: np.ndarray | None = None
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def lpips_weights_path(option: str | Path | None) -> Path | None:
    """The --lpips-weights option, else $SGTOOL_LPIPS_WEIGHTS, else None."""
    if option:
        return Path(option)
    env = os.environ.get(LPIPS_ENV)
    return Path(env) if env else None


def align_for_views(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """[4, 4] rigid S with ``est_i ~ S @ gt_i``, fitted on whole poses (not centres only).

    Rotation: the rotation closest (Frobenius) to ``sum_i R_est_i R_gt_i^T`` (chordal L2 mean
    of the per-frame rotation offsets); translation: ``mean_i (c_est_i - R c_gt_i)``. Exact
    when the estimate is a rigidly moved copy of the ground truth, and well posed for short or
    straight trajectories where camera centres alone leave the rotation free or let position
    drift tilt it (what moving ground-truth poses of novel views into the map frame needs).
    """
    est = np.asarray(est_c2w, dtype=np.float64)
    gt = np.asarray(gt_c2w, dtype=np.float64)
    m = np.einsum("nij,nkj->ik", est[:, :3, :3], gt[:, :3, :3])  # sum R_est R_gt^T
    u, _, vt = np.linalg.svd(m)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    t = (est[:, :3, 3] - gt[:, :3, 3] @ rot.T).mean(0)
    s = np.eye(4)
    s[:3, :3], s[:3, 3] = rot, t
    return s


def _gt_poses(run: Run, sequence, src: list[int]) -> list[np.ndarray | None]:
    """Ground-truth c2w of each processed frame: from the checkpoint, else from the sequence."""
    rec = run.record.gt_c2w
    if len(rec) >= len(run.c2w):
        return [None if g is None else np.asarray(g, dtype=np.float64) for g in rec[: len(run.c2w)]]
    return [sequence[i].c2w for i in src]


class _SetAccumulator:
    """Per-frame values and the semantic confusion of one frame set."""

    def __init__(self, num_classes: int):
        self.values: dict[str, list[float]] = {k: [] for k in IMAGE_KEYS}
        self.values["miou"] = []
        self.values["coverage"] = []
        self.frames: list[int] = []
        self.sem = PerFrameMIoU(num_classes) if num_classes else None
        self.sem_covered = PerFrameMIoU(num_classes) if num_classes else None
        self.sem_2d = ConfusionMatrix(num_classes) if num_classes else None

    def summary(self, prefix: str, class_names: list[str] | None) -> dict[str, Any]:
        out: dict[str, Any] = {f"{prefix}eval_frames" if prefix else "eval_frames": self.frames}
        for k in IMAGE_KEYS:
            vals = [v for v in self.values[k] if v is not None and math.isfinite(v)]
            out[prefix + k] = float(np.mean(vals)) if vals else None
        if self.sem is not None and self.sem.global_cm.total > 0:
            cm = self.sem.global_cm
            names = class_names or [str(c) for c in range(cm.num_classes)]
            iou = cm.per_class_iou()
            out[prefix + "miou"] = cm.miou()
            out[prefix + "miou_per_frame"] = self.sem.mean()
            out[prefix + "pixel_accuracy"] = cm.pixel_accuracy()
            out[prefix + "per_class_iou"] = {
                names[c]: float(iou[c]) for c in range(len(iou)) if not math.isnan(iou[c])
            }
            out[prefix + "classes_absent"] = [names[c] for c in cm.absent_classes()]
        cov = self.values["coverage"]
        out[prefix + "coverage"] = float(np.mean(cov)) if cov else None
        if self.sem_covered is not None and self.sem_covered.global_cm.total > 0:
            out[prefix + "miou_covered"] = self.sem_covered.global_cm.miou()
        if self.sem_2d is not None and self.sem_2d.total > 0:
            out[prefix + "miou_2d_input"] = self.sem_2d.miou()
        return out


def _frame_metrics(
    view, frame, acc: _SetAccumulator, lp_model, labels_2d: np.ndarray | None = None
) -> dict[str, float] | None:
    """One view's image and semantic numbers, added to ``acc``; ``labels_2d`` [H, W] are the
    2D labels SLAM was (or, for a view it never saw, would have been) given, scored on the
    same pixels as the map's labels (``miou_2d_input``)."""
    gt_rgb = frame.rgb.numpy()
    gt_depth = frame.depth.numpy()
    valid = gt_depth > 0
    if not valid.any():
        return None
    vz = valid[..., None].astype(np.float32)
    rz, gz = view.rgb * vz, gt_rgb * vz
    rec = {
        "psnr_db": psnr(view.rgb, gt_rgb, mask=valid),
        "ssim": ssim(view.rgb, gt_rgb, mask=valid) if min(valid.shape) >= 11 else math.nan,
        "psnr_paper_db": psnr(rz, gz),
        "ms_ssim": ms_ssim(rz, gz) if min(valid.shape) >= 11 else math.nan,
        "lpips": lpips(rz, gz, lp_model) if lp_model is not None else None,
        "depth_l1_cm": depth_l1_cm(view.depth, gt_depth),
        "miou": None,
        "coverage": float((view.silhouette[valid] >= COVERED_SILHOUETTE).mean()) * 100.0,
    }
    if acc.sem is not None and view.labels is not None and frame.truth_labels is not None:
        gl = frame.truth_labels.numpy().copy()
        gl[~valid] = -1
        rec["miou"] = acc.sem.update(view.labels, gl)
        if labels_2d is not None:
            acc.sem_2d.update(np.where(labels_2d < 0, 0, labels_2d), gl)
        gl[view.silhouette < COVERED_SILHOUETTE] = -1
        acc.sem_covered.update(view.labels, gl)
    for k, v in rec.items():
        acc.values[k].append(v)
    return rec


def _none(frame) -> None:
    return None


def _input_labels(run: Run, names, num_classes: int, warnings: list[str]):
    """``frame -> [H, W] labels or None``: what SLAM was given as 2D labels for a frame.

    ``--semantics net``: the run's segmentation model on the frame (for novel views too: what
    it would have given there); dataset labels that are noisy beside exact ``eval_labels``:
    the noisy ones (novel views have exact labels only, so None); else None.
    """
    sem = run.config.get("semantics", {}) if run.config else {}
    if sem.get("source") == "net":
        from sgtool.semantics.sources import NetSource

        model = sem.get("seg_model", "")
        if not model or not Path(model).is_file():
            warnings.append(f"segmentation model {model!r} not found: no miou_2d_input")
            return _none
        net = NetSource(model, sem.get("backbone_weights") or None, run.map.num_features)
        if len(net.class_names) != num_classes or (names and net.class_names != list(names)):
            return _none

        def from_net(frame) -> np.ndarray:
            return net.predict(frame.rgb, frame.depth)[0].cpu().numpy()

        return from_net

    def from_dataset(frame) -> np.ndarray | None:
        if frame.eval_labels is None or frame.labels is None:
            return None
        return frame.labels.cpu().numpy()

    return from_dataset


def evaluate_run(
    run_dir: str | Path,
    *,
    seq: str | Path | None = None,
    fmt: str | None = None,
    every: int = 5,
    novel: bool = False,
    lpips_weights: str | Path | None = None,
    backend: str = "auto",
    device: torch.device | str = "cpu",
    num_samples: int = 4,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Evaluate a run folder against its sequence (see the module docstring).

    Args:
        run_dir: the ``--out`` folder of ``sgtool slam``.
        seq: dataset folder; default: the path recorded in the checkpoint.
        fmt: dataset format; default: the recorded one.
        every: evaluate every k-th processed frame of the ``tracked`` set.
        novel: also evaluate ``SEQ/novel`` (DataError when it is missing).
        lpips_weights: local AlexNet-LPIPS state dict (else ``$SGTOOL_LPIPS_WEIGHTS``, else
            LPIPS is reported as ``n/a``).
        backend, device: renderer backend and torch device.
        num_samples: tracked frames kept for the report grid (plus one held-out / novel view).
        progress: called as ``progress(done, total)`` after each rendered frame.

    Returns:
        :class:`EvalResult` (nothing is written; see :func:`write_metrics`).
    """
    from sgtool.errors import ConfigError, DataError

    if every < 1:
        raise ConfigError(f"--every must be >= 1, got {every}")
    run = load_run(run_dir)
    if len(run.c2w) == 0:
        raise DataError(
            f"{Path(run_dir) / 'checkpoint.pt'} holds no frames; run `sgtool slam` longer"
        )
    sequence, dc, src = open_run_sequence(run, seq, fmt)
    names = run.class_names
    num_classes = run.classifier.out_features if run.classifier is not None else 0
    if names and len(names) != num_classes:
        names = None
    gt = _gt_poses(run, sequence, src)
    traj = _trajectory_part(run, gt)
    warnings = list(traj.warnings)
    processed, in_sequence = len(run.c2w), frames_in_sequence(len(sequence), dc)
    if processed < in_sequence:
        warnings.append(
            f"unfinished run: it covers {processed} of the sequence's {in_sequence} frames "
            "(continue it with `sgtool slam SEQ --out RUN --resume`)"
        )
    plan = _plan_frames(run, gt, traj.aligned, every, novel, seq, fmt, dc, warnings)
    lp_path = lpips_weights_path(lpips_weights)
    lp_model = load_lpips(lp_path) if lp_path is not None else None
    renderer = run_renderer(run, backend, device)
    input_labels = _input_labels(run, names, num_classes, warnings) if num_classes else _none
    scored = _score_frames(
        run, plan, sequence, src, dc, gt, traj.view_align, renderer, num_classes, lp_model,
        _sample_picks(plan, num_samples), progress, input_labels,
    )  # fmt: skip

    metrics = dict(traj.metrics)
    metrics["frames_processed"] = processed
    metrics["frames_in_sequence"] = in_sequence
    for kind, prefix in SETS.items():
        if kind != "tracked" and not scored.accs[kind].frames:
            continue
        metrics.update(scored.accs[kind].summary(prefix, names))
    if plan.novel_seq is not None:
        metrics["novel_views"] = len(plan.novel_seq)
    if not scored.accs["tracked"].frames:
        warnings.append("no tracked frame with ground-truth depth to evaluate")
    metrics["eval"] = {
        "every": every,
        "sequence": str(sequence.path),
        "backend": backend,
        "lpips": str(lp_path) if lp_path is not None else NO_LPIPS,
        "holdout_frames": plan.holdout,
        "ms_ssim_scales": ms_ssim_levels(run.camera.height, run.camera.width),
        "warnings": warnings,
    }
    per_frame = dict(traj.per_frame)
    per_frame["frames"] = {k: {str(i): r for i, r in v.items()} for k, v in scored.records.items()}
    palette = class_palette(run, num_classes) if num_classes else None
    return EvalResult(metrics, per_frame, scored.samples, names, palette, traj.traj, warnings)


def frames_in_sequence(num_raw: int, data: DataConfig) -> int:
    """How many frames `sgtool slam` processes of a sequence of ``num_raw`` frames under the
    run's ``[data]`` selection (``range(start, num_raw, stride)``, at most ``max_frames``)."""
    n = len(range(data.start, num_raw, data.stride))
    return min(n, data.max_frames) if data.max_frames else n


# the steps of evaluate_run --------------------------------------------------------------------
@dataclass
class _TrajectoryPart:
    """ATE / RPE of the run against ground truth and the world alignment used for views."""

    metrics: dict[str, Any] = field(default_factory=dict)
    per_frame: dict[str, Any] = field(default_factory=dict)  # "ate_cm": {frame: cm}
    traj: dict[str, np.ndarray] = field(default_factory=dict)  # for the trajectory plot
    view_align: np.ndarray = field(default_factory=lambda: np.eye(4))  # [4, 4] est ~ S gt
    aligned: bool = False  # at least 3 frames with ground truth
    warnings: list[str] = field(default_factory=list)


def _trajectory_part(run: Run, gt: list[np.ndarray | None]) -> _TrajectoryPart:
    """ATE and RPE over the frames with ground truth (needs three); see docs/metrics.md."""
    out = _TrajectoryPart()
    idx = [i for i, g in enumerate(gt) if g is not None]
    if len(idx) < 3:
        out.warnings.append("fewer than 3 frames with ground-truth poses: no ATE/RPE")
        return out
    est_g = run.c2w[idx]
    gt_g = np.stack([gt[i] for i in idx])
    a = ate(est_g, gt_g)
    errs = ate_errors(est_g, gt_g) * 100.0
    metrics = out.metrics
    metrics.update({f"ate_{k}": v for k, v in a.items() if k != "frames"})
    metrics["ate_frames"] = a["frames"]
    consecutive = idx == list(range(idx[0], idx[0] + len(idx)))
    if not consecutive:
        out.warnings.append("RPE uses consecutive frames that have ground truth (gaps skipped)")
    r = rpe(est_g, gt_g, delta=1)
    metrics.update({f"rpe_{k}": r[k] for k in ("trans_rmse_cm", "trans_mean_cm",
                                               "rot_rmse_deg", "rot_mean_deg")})  # fmt: skip
    out.per_frame["ate_cm"] = dict(zip(idx, errs.tolist(), strict=True))
    from sgtool.metrics.trajectory import align_trajectory

    aligned, _ = align_trajectory(est_g, gt_g)
    out.traj = {
        "index": np.asarray(idx),
        "est": aligned[:, :3, 3],
        "gt": gt_g[:, :3, 3],
        "err_cm": errs,
    }
    out.view_align = align_for_views(est_g, gt_g)
    out.aligned = True
    return out


@dataclass
class _FramePlan:
    """Which frames are rendered: (set, index) jobs, in order."""

    tracked: list[int]
    holdout: list[int]
    jobs: list[tuple[str, int]]
    novel_seq: Any = None  # the SEQ/novel sequence, when evaluated


def _plan_frames(
    run: Run, gt, aligned: bool, every: int, novel: bool, seq, fmt, dc, warnings: list[str]
) -> _FramePlan:
    """The tracked, held-out and novel frames to evaluate (appends to ``warnings``)."""
    from sgtool.errors import DataError

    n = len(run.c2w)
    skipped = run.record.skipped_frames()
    holdout = sorted(i for i in run.record.holdout if i < n)
    hset = set(holdout)
    tracked = [i for i in range(0, n, every) if i not in hset and i not in skipped]
    jobs: list[tuple[str, int]] = [("tracked", i) for i in tracked]
    if holdout and not aligned:
        warnings.append("held-out frames need ground-truth poses; not evaluated")
    else:
        jobs += [("holdout", i) for i in holdout if gt[i] is not None]
    novel_seq = None
    if novel:
        npath = (Path(seq) if seq else Path(run.sequence.get("path", ""))) / "novel"
        if not npath.is_dir():
            raise DataError(
                f"{npath}: no novel views; write them with `sgtool synth OUT --novel N`"
            )
        from sgtool.data import open_sequence

        novel_seq = open_sequence(
            npath, format=fmt or run.sequence.get("format") or None,
            downscale=dc.downscale, crop=dc.crop,
        )  # fmt: skip
        if not cameras_match(novel_seq.camera, run.camera):
            raise DataError(
                f"{npath}: the novel views' camera at the SLAM resolution differs from the run's; "
                "write them with the same `sgtool synth` settings as the sequence"
            )
        if not aligned:
            warnings.append("novel views are placed with the ground-truth world frame unaligned")
        jobs += [("novel", j) for j in range(len(novel_seq))]
    return _FramePlan(tracked, holdout, jobs, novel_seq)


def _sample_picks(plan: _FramePlan, num_samples: int) -> set[tuple[str, int]]:
    """The (set, index) frames kept as images for the report grid."""
    picks: set[tuple[str, int]] = set()
    if plan.tracked and num_samples > 0:
        spots = np.linspace(0, len(plan.tracked) - 1, num_samples).round().astype(int)
        picks = {("tracked", plan.tracked[int(p)]) for p in spots}
    if plan.holdout:
        picks.add(("holdout", plan.holdout[len(plan.holdout) // 2]))
    if plan.novel_seq is not None and len(plan.novel_seq):
        picks.add(("novel", 0))
    return picks


@dataclass
class _Scored:
    accs: dict[str, _SetAccumulator]
    records: dict[str, dict[int, dict]]
    samples: list[Sample]


def _score_frames(
    run: Run, plan: _FramePlan, sequence, src: list[int], dc, gt, view_align: np.ndarray,
    renderer, num_classes: int, lp_model, picks: set[tuple[str, int]], progress,
    input_labels=_none,
) -> _Scored:  # fmt: skip
    """Render every planned frame and score it against its observation."""
    from sgtool.errors import DataError

    novel_seq = plan.novel_seq
    accs = {k: _SetAccumulator(num_classes) for k in SETS}
    samples: list[Sample] = []
    records: dict[str, dict[int, dict]] = {k: {} for k in SETS}
    cache: dict = {}
    for done, (kind, i) in enumerate(plan.jobs, 1):
        if kind == "tracked":
            frame = load_frame(sequence, src[i], dc)
            pose = run.c2w[i]
        elif kind == "holdout":
            frame = load_frame(sequence, src[i], dc)
            pose = view_align @ gt[i]
        else:
            frame = load_frame(novel_seq, i, dc)
            if frame.gt_c2w is None:
                raise DataError(f"{novel_seq.path}: novel view {i} has no pose")
            pose = view_align @ frame.gt_c2w
        if tuple(frame.rgb.shape[:2]) != (run.camera.height, run.camera.width):
            raise DataError(
                f"{sequence.path}: frames at the SLAM resolution are "
                f"{frame.rgb.shape[1]}x{frame.rgb.shape[0]}, the run's camera is "
                f"{run.camera.width}x{run.camera.height}; pass the sequence the run used with --seq"
            )
        view = render_view(run, pose, renderer=renderer, _cache=cache)
        rec = _frame_metrics(view, frame, accs[kind], lp_model, input_labels(frame))
        if rec is not None:
            accs[kind].frames.append(i)
            records[kind][i] = rec
            if (kind, i) in picks:
                gd = frame.depth.numpy()
                err = np.where(gd > 0, np.abs(view.depth - gd) * 100.0, np.nan)
                gl = None if frame.truth_labels is None else frame.truth_labels.numpy()
                samples.append(Sample(kind, i, frame.rgb.numpy(), view.rgb, err, gl, view.labels))
        if progress is not None:
            progress(done, len(plan.jobs))
    return _Scored(accs, records, samples)


def write_metrics(run_dir: str | Path, result: EvalResult) -> Path:
    """Merge ``result.metrics`` into RUN/metrics.json (existing keys kept; atomic write)."""
    import json

    from sgtool.errors import RunFolderError
    from sgtool.run_folder import write_json

    path = Path(run_dir) / "metrics.json"
    old: dict[str, Any] = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise RunFolderError(
                f"{path}: not valid JSON ({exc}); delete it and re-run `sgtool eval`"
            ) from exc
    old.update(json_safe(result.metrics))
    write_json(path, old)
    return path
