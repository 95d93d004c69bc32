"""Trajectory metrics: rigid alignment (Horn / Umeyama), ATE and RPE.

Conventions (written out in docs/metrics.md):
    - Poses are camera-to-world ``c2w`` [T, 4, 4], metres; the estimate is aligned onto the
      ground truth (``gt ~ s R est + t``), as evo's ``ape --align`` does.
    - ATE is the translation error of the aligned estimate per frame; ``rmse_cm`` is the
      root-mean-square, ``mean_cm`` the mean. The SplaTAM / SemGauss-SLAM code reports the
      mean under the name "ATE RMSE".
    - RPE compares frame-to-frame motions ``inv(P_i) P_{i+delta}`` (evo's ``rpe``, delta in frames,
      no alignment needed: relative motions are invariant to a rigid change of world frame).
"""

from __future__ import annotations

import numpy as np


def _as_points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be [T, 3], got {list(a.shape)}")
    return a


def _as_poses(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be [T, 4, 4], got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds non-finite values")
    return a


def align_rigid(
    src: np.ndarray,  # [T, 3]
    dst: np.ndarray,  # [T, 3]
    with_scale: bool = False,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (or rigid) transform taking ``src`` onto ``dst`` (Umeyama 1991).

    Minimises ``sum_i |dst_i - (s R src_i + t)|^2``.

    Args:
        src: [T, 3] points, metres (e.g. estimated camera centres).
        dst: [T, 3] corresponding points, metres (e.g. ground-truth camera centres).
        with_scale: also estimate the scale ``s`` (else ``s = 1``).

    Returns:
        (R [3, 3] rotation with det +1, t [3] metres, s float).

    Example:
        >>> R, t, s = align_rigid(est_c2w[:, :3, 3], gt_c2w[:, :3, 3])
    """
    src = _as_points(src, "src")
    dst = _as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(
            f"src {list(src.shape)} and dst {list(dst.shape)} must have the same shape"
        )
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"alignment needs at least 3 points, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / n  # [3, 3]
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    if with_scale:
        var_s = (xs**2).sum() / n
        s = float(np.trace(np.diag(d) @ sign) / var_s) if var_s > 0 else 1.0
    else:
        s = 1.0
    t = mu_d - s * rot @ mu_s
    return rot, t, s


def align_trajectory(
    est_c2w: np.ndarray,  # [T, 4, 4]
    gt_c2w: np.ndarray,  # [T, 4, 4]
    with_scale: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The estimate moved onto the ground truth by the best rigid (or similarity) transform.

    Returns:
        (aligned_est_c2w [T, 4, 4], S [4, 4]) where ``aligned = S @ est`` (with a similarity S the
        rotation part of each pose stays orthonormal: only the camera centres are scaled).
    """
    est = _as_poses(est_c2w, "est_c2w")
    gt = _as_poses(gt_c2w, "gt_c2w")
    if est.shape != gt.shape:
        raise ValueError(f"est_c2w {list(est.shape)} and gt_c2w {list(gt.shape)} differ in length")
    rot, t, s = align_rigid(est[:, :3, 3], gt[:, :3, 3], with_scale=with_scale)
    out = est.copy()
    out[:, :3, :3] = rot @ est[:, :3, :3]
    out[:, :3, 3] = s * est[:, :3, 3] @ rot.T + t
    S = np.eye(4)  # noqa: N806
    S[:3, :3] = s * rot
    S[:3, 3] = t
    return out, S


def _stats_cm(err_m: np.ndarray) -> dict[str, float]:
    e = err_m * 100.0
    return {
        "rmse_cm": float(np.sqrt(np.mean(e**2))),
        "mean_cm": float(np.mean(e)),
        "median_cm": float(np.median(e)),
        "max_cm": float(np.max(e)),
        "min_cm": float(np.min(e)),
        "std_cm": float(np.std(e)),
    }


def ate_errors(
    est_c2w: np.ndarray,  # [T, 4, 4]
    gt_c2w: np.ndarray,  # [T, 4, 4]
    align: bool = True,
    with_scale: bool = False,
) -> np.ndarray:
    """Per-frame absolute translation error [T] in metres (after alignment when ``align``)."""
    est = _as_poses(est_c2w, "est_c2w")
    gt = _as_poses(gt_c2w, "gt_c2w")
    if est.shape != gt.shape:
        raise ValueError(f"est_c2w {list(est.shape)} and gt_c2w {list(gt.shape)} differ in length")
    if align:
        est, _ = align_trajectory(est, gt, with_scale=with_scale)
    return np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)


def ate(
    est_c2w: np.ndarray,  # [T, 4, 4]
    gt_c2w: np.ndarray,  # [T, 4, 4]
    align: bool = True,
    with_scale: bool = False,
) -> dict[str, float]:
    """Absolute trajectory error (translation part), in centimetres.

    Args:
        est_c2w: [T, 4, 4] estimated camera-to-world poses, metres.
        gt_c2w: [T, 4, 4] ground-truth poses of the same frames.
        align: rigidly align the estimate onto the ground truth first (evo ``--align``).
        with_scale: also fit a scale (evo ``--correct_scale``); off for RGB-D.

    Returns:
        dict with rmse_cm, mean_cm, median_cm, max_cm, min_cm, std_cm and frames.
        The authors' "ATE RMSE" is ``mean_cm``.
    """
    err = ate_errors(est_c2w, gt_c2w, align=align, with_scale=with_scale)
    out = _stats_cm(err)
    out["frames"] = int(err.shape[0])
    return out


def _inv(p: np.ndarray) -> np.ndarray:
    out = np.zeros_like(p)
    rt = np.swapaxes(p[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ p[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rpe_errors(
    est_c2w: np.ndarray,  # [T, 4, 4]
    gt_c2w: np.ndarray,  # [T, 4, 4]
    delta: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair relative pose errors for pairs (i, i + delta).

    E_i = inv(inv(G_i) G_{i+d}) (inv(P_i) P_{i+d}); returns (translation [T-d] metres,
    rotation [T-d] degrees) of E_i.
    """
    est = _as_poses(est_c2w, "est_c2w")
    gt = _as_poses(gt_c2w, "gt_c2w")
    if est.shape != gt.shape:
        raise ValueError(f"est_c2w {list(est.shape)} and gt_c2w {list(gt.shape)} differ in length")
    if delta < 1 or delta >= est.shape[0]:
        raise ValueError(f"delta must be in [1, {est.shape[0] - 1}], got {delta}")
    rel_est = _inv(est[:-delta]) @ est[delta:]
    rel_gt = _inv(gt[:-delta]) @ gt[delta:]
    e = _inv(rel_gt) @ rel_est
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    cos = np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return trans, rot


def rpe(
    est_c2w: np.ndarray,  # [T, 4, 4]
    gt_c2w: np.ndarray,  # [T, 4, 4]
    delta: int = 1,
) -> dict[str, float]:
    """Relative pose error over frame steps of ``delta``.

    Returns:
        dict with trans_rmse_cm, trans_mean_cm, trans_median_cm, trans_max_cm (per step),
        rot_rmse_deg, rot_mean_deg, rot_median_deg, rot_max_deg, delta and pairs.
    """
    trans, rot = rpe_errors(est_c2w, gt_c2w, delta=delta)
    tc = trans * 100.0
    return {
        "trans_rmse_cm": float(np.sqrt(np.mean(tc**2))),
        "trans_mean_cm": float(np.mean(tc)),
        "trans_median_cm": float(np.median(tc)),
        "trans_max_cm": float(np.max(tc)),
        "rot_rmse_deg": float(np.sqrt(np.mean(rot**2))),
        "rot_mean_deg": float(np.mean(rot)),
        "rot_median_deg": float(np.median(rot)),
        "rot_max_deg": float(np.max(rot)),
        "delta": int(delta),
        "pairs": int(trans.shape[0]),
    }
