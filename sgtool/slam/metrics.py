"""Run metrics (metrics.json): trajectory error and render quality at the estimated poses.

Render metrics use the final map on every ``eval.every``-th processed frame (skipped frames
excluded), at the SLAM resolution, on pixels with valid depth: PSNR and SSIM of the colour,
depth L1 in cm, and a global confusion matrix of the classifier's argmax labels (mIoU in
percent, plus per-class IoU). The metric definitions live in :mod:`sgtool.eval`.
"""

from __future__ import annotations

import math
import resource
import sys
from typing import Any

import numpy as np
import torch

from sgtool.geometry.se3 import c2w_to_w2c


def peak_rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


def trajectory_metrics(est: np.ndarray, gt_list: list[np.ndarray | None]) -> dict[str, Any]:
    """ATE (rigid alignment, no scale) over the frames that have ground truth."""
    from sgtool.metrics.trajectory import ate, ate_errors

    idx = [i for i, g in enumerate(gt_list) if g is not None]
    if len(idx) < 3:  # a rigid alignment needs three poses
        return {}
    gt = np.stack([gt_list[i] for i in idx])
    a = ate(est[idx], gt)
    errs = ate_errors(est[idx], gt)
    return {
        "ate_rmse_cm": a["rmse_cm"],
        "ate_mean_cm": a["mean_cm"],
        "ate_median_cm": a["median_cm"],
        "ate_max_cm": a["max_cm"],
        "ate_frames": a["frames"],
        "_ate_per_frame_cm": dict(zip(idx, (errs * 100).tolist(), strict=True)),
    }


def running_ate_cm(est: list[np.ndarray], gt: list[np.ndarray | None]) -> float | None:
    """ATE RMSE (cm) of the poses so far, or None without enough ground truth."""
    idx = [i for i, g in enumerate(gt) if g is not None]
    if len(idx) < 3:
        return None
    from sgtool.metrics.trajectory import ate

    return ate(np.stack([est[i] for i in idx]), np.stack([gt[i] for i in idx]))["rmse_cm"]


@torch.no_grad()
def render_metrics(pipeline) -> dict[str, Any]:
    """PSNR / SSIM / depth L1 / mIoU of the final map at the estimated poses."""
    from sgtool.metrics.image import depth_l1_cm, psnr, ssim
    from sgtool.metrics.semantic import ConfusionMatrix

    p = pipeline
    every = p.cfg.eval.every
    skipped = {s.index for s in p.stats if s.skipped}
    frames = [i for i in range(0, len(p.poses), every) if i not in skipped]
    if not frames or len(p.gmap) == 0:
        return {}
    # map labels are scored only where the dataset's classes are the run's (a 2D model may
    # have its own class list)
    semantic = p.classifier is not None and (
        list(p.sequence.class_names or []) == list(p.semantics.class_names or [])
    )
    cm = ConfusionMatrix(p.semantics.num_classes) if semantic else None
    # the 2D labels SLAM was given, scored like the map (miou_2d_input): a model's own labels
    # (--semantics net), or dataset labels that are noisy beside exact eval labels
    net = semantic and hasattr(p.semantics, "predict")
    cm_2d = ConfusionMatrix(p.semantics.num_classes) if semantic else None
    per: dict[str, list[float]] = {"psnr_db": [], "ssim": [], "depth_l1_cm": []}
    used = []
    for i in frames:
        f = p.load_frame(i)
        valid = f.depth > 0
        if not bool(valid.any()):
            continue
        w2c = c2w_to_w2c(torch.from_numpy(p.poses[i]).float().to(p.device))
        out = p.renderer.render_map(p.gmap, p.camera, w2c, features=semantic)
        rgb = out.rgb.clamp(0, 1).cpu()
        per["psnr_db"].append(psnr(rgb, f.rgb.cpu(), mask=valid.cpu()))
        per["ssim"].append(ssim(rgb, f.rgb.cpu(), mask=valid.cpu()))
        per["depth_l1_cm"].append(depth_l1_cm(out.depth.cpu(), f.depth.cpu()))
        truth = f.truth_labels
        if semantic and truth is not None:
            pred = p.classifier(out.features).argmax(-1)
            gt = torch.where(valid, truth, torch.full_like(truth, -1))
            cm.update(pred.cpu().numpy(), gt.cpu().numpy())
            if net:
                cm_2d.update(p.semantics.predict(f.rgb, f.depth)[0].cpu().numpy(), gt.cpu().numpy())
            elif f.eval_labels is not None and f.labels is not None:
                cm_2d.update(f.labels.clamp_min(0).cpu().numpy(), gt.cpu().numpy())
        used.append(i)
    res: dict[str, Any] = {"eval_frames": used}
    for k, v in per.items():
        finite = [x for x in v if math.isfinite(x)]
        res[k] = float(np.mean(finite)) if finite else math.nan
    res["_per_frame"] = {k: dict(zip(used, v, strict=True)) for k, v in per.items()}
    if semantic and cm is not None and cm.total > 0:
        res["miou"] = cm.miou()
        if cm_2d is not None and cm_2d.total > 0:
            res["miou_2d_input"] = cm_2d.miou()
        names = p.semantics.class_names or [str(c) for c in range(p.semantics.num_classes)]
        iou = cm.per_class_iou()
        res["per_class_iou"] = {
            names[c]: (None if math.isnan(iou[c]) else float(iou[c])) for c in range(len(iou))
        }
    return res


#: metrics.json keys of loop closure (0 when ``loop.enabled`` is false)
LOOP_KEYS = ("loops_tested", "loops_accepted", "loops_pruned", "relocalisations")


def loop_metrics(pipeline) -> dict[str, Any]:
    """Loop-closure counters (``loops_*``, ``relocalisations``) and the lost frames."""
    p = pipeline
    out: dict[str, Any] = dict.fromkeys(LOOP_KEYS, 0)
    if getattr(p, "loop", None) is not None:
        out.update(p.loop.counts())
    out["frames_lost"] = sum(1 for s in p.stats if s.lost)
    out["lost_frames"] = [s.index for s in p.stats if s.lost]
    out["relocalised_frames"] = [s.index for s in p.stats if s.relocalised]
    return out


def run_metrics(pipeline) -> dict[str, Any]:
    """Everything metrics.json holds (keys starting with ``_`` are for plots only)."""
    p = pipeline
    n = len(p.poses)
    out: dict[str, Any] = {
        "frames": n,
        "seconds": p.elapsed,
        "seconds_per_frame": p.elapsed / n if n else math.nan,
        "num_gaussians": len(p.gmap),
        "peak_rss_mb": peak_rss_mb(),
        "ba_seconds": p.ba_seconds,
        "timing_s": p.timing(),
        "keyframes": len(p.keyframes),
        "skipped_frames": [s.index for s in p.stats if s.skipped],
        "tracking_failures": [s.index for s in p.stats if s.track_failed],
        "track_failures": sum(1 for s in p.stats if s.track_failed),
        "track_recovered": sum(1 for s in p.stats if s.track_recovered),
        "track_recovered_frames": [s.index for s in p.stats if s.track_recovered],
        "backend": p.backend,
        "device": str(p.device),
        "semantics": p.cfg.semantics.source,
        "resolution": [p.camera.width, p.camera.height],
        "holdout": p.holdout[: sum(1 for i in p.holdout if i < n)],
    }
    out.update(loop_metrics(p))
    if hasattr(p.semantics, "predict"):  # --semantics net: time in the 2D model (this process)
        out["seg_model_seconds"] = float(p.semantics.seconds)
        out["seg_embedding_scale"] = p.semantics.embedding_scale  # map embedding = model's / it
    out.update(trajectory_metrics(p.estimated_c2w(), p.gt_poses))
    out.update(render_metrics(p))
    return out
