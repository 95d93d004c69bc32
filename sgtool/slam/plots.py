"""plots/*.png of a run (matplotlib, Agg):

trajectory.png      the same drawing as RUN/report/trajectory.png (sgtool.metrics.figures): top
                    view, ground truth grey, the rigidly aligned estimate coloured by ATE (cm)
tracking.png        per frame: ATE (with ground truth), seconds, Gaussian count, tracking loss
render_metrics.png  PSNR, SSIM and depth L1 of the evaluated frames
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sgtool.metrics.figures import METRIC_LABELS, plot_trajectory, pyplot, save_png


def write_plots(out_dir: Path, pipeline, metrics: dict[str, Any]) -> list[Path]:
    plt = pyplot()
    out_dir = Path(out_dir)
    written = []
    est_c2w = pipeline.estimated_c2w()
    gt_idx = [i for i, g in enumerate(pipeline.gt_poses) if g is not None]
    if len(gt_idx) >= 3:
        from sgtool.metrics.trajectory import align_trajectory

        gt = np.stack([pipeline.gt_poses[i] for i in gt_idx])
        aligned, _ = align_trajectory(est_c2w[gt_idx], gt)
        err_cm = 100.0 * np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
        plot_trajectory(out_dir / "trajectory.png", aligned[:, :3, 3], gt[:, :3, 3], err_cm)
    else:
        plot_trajectory(out_dir / "trajectory.png", est_c2w[:, :3, 3])
    written.append(out_dir / "trajectory.png")

    st = pipeline.stats
    idx = [s.index for s in st]
    panels = [
        ("seconds per frame", [s.seconds for s in st]),
        ("Gaussians", [s.num_gaussians for s in st]),
        ("tracking loss", [s.track_loss for s in st]),
    ]
    ate = metrics.get("_ate_per_frame_cm")
    if ate:
        panels.insert(0, ("ATE (cm)", [ate.get(i, np.nan) for i in idx]))
    fig, axs = plt.subplots(len(panels), 1, figsize=(7, 2.0 * len(panels)), sharex=True)
    for a, (title, ys) in zip(np.atleast_1d(axs), panels, strict=True):
        a.plot(idx, ys, ".-", ms=3)
        a.set_ylabel(title)
        a.grid(alpha=0.3)
    np.atleast_1d(axs)[-1].set_xlabel("frame")
    save_png(fig, out_dir / "tracking.png")
    written.append(out_dir / "tracking.png")
    plt.close(fig)

    pf = metrics.get("_per_frame")
    if pf:
        fig, axs = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
        for a, key in zip(axs, ("psnr_db", "ssim", "depth_l1_cm"), strict=True):
            xs = sorted(pf[key])
            a.plot(xs, [pf[key][x] for x in xs], "o-", ms=3)
            a.set_ylabel(METRIC_LABELS[key])
            a.grid(alpha=0.3)
        axs[-1].set_xlabel("frame")
        save_png(fig, out_dir / "render_metrics.png")
        written.append(out_dir / "render_metrics.png")
        plt.close(fig)
    return written


def plot_loop_correction(
    path: Path,
    gt_c2w: np.ndarray,
    before_c2w: np.ndarray,
    after_c2w: np.ndarray,
    loop_pairs: np.ndarray | None = None,
    title: str = "loop closure, top view",
) -> dict[str, float]:
    """A trajectory before and after loop correction against the ground truth, top view.

    Both estimates are rigidly aligned onto the ground truth on all frames (as ATE is); the
    ground truth is a grey line, the estimate before correction a dashed red line, after it a
    blue line, and each loop edge (``loop_pairs`` [E, 2] frame indices) a thin green segment
    between the corrected poses it joins. The legend gives each estimate's ATE RMSE.

    Args:
        path: the PNG to write.
        gt_c2w, before_c2w, after_c2w: [T, 4, 4] c2w of the same T frames (metres).
        loop_pairs: [E, 2] int frame indices (rows of the trajectories), or None.

    Returns:
        {"ate_before_cm", "ate_after_cm"}: ATE RMSE of each estimate (cm).
    """
    from sgtool.metrics.figures import top_view_axes
    from sgtool.metrics.trajectory import align_trajectory

    gt_c2w, before_c2w, after_c2w = (np.asarray(a, np.float64) for a in (gt_c2w, before_c2w,
                                                                          after_c2w))  # fmt: skip
    if not (gt_c2w.shape == before_c2w.shape == after_c2w.shape) or gt_c2w.ndim != 3:
        raise ValueError(
            f"gt {list(gt_c2w.shape)}, before {list(before_c2w.shape)} and after "
            f"{list(after_c2w.shape)} must all be [T, 4, 4] for the same T frames"
        )
    gt = gt_c2w[:, :3, 3]
    before = align_trajectory(before_c2w, gt_c2w)[0][:, :3, 3]
    after = align_trajectory(after_c2w, gt_c2w)[0][:, :3, 3]
    ate = {
        "ate_before_cm": float(100 * np.sqrt(np.mean(np.sum((before - gt) ** 2, 1)))),
        "ate_after_cm": float(100 * np.sqrt(np.mean(np.sum((after - gt) ** 2, 1)))),
    }
    plt = pyplot()
    a, b = top_view_axes(gt)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(gt[:, a], gt[:, b], "-", color="0.6", lw=3, label="ground truth")
    ax.plot(before[:, a], before[:, b], "--", color="C3", lw=1.2,
            label=f"before correction (ATE {ate['ate_before_cm']:.2f} cm)")  # fmt: skip
    ax.plot(after[:, a], after[:, b], "-", color="C0", lw=1.2,
            label=f"after correction (ATE {ate['ate_after_cm']:.2f} cm)")  # fmt: skip
    pairs = np.zeros((0, 2), int) if loop_pairs is None else np.asarray(loop_pairs, int)
    for k, (i, j) in enumerate(pairs.reshape(-1, 2)):
        ax.plot([after[i, a], after[j, a]], [after[i, b], after[j, b]], "-", color="C2", lw=0.8,
                label="loop edges" if k == 0 else None)  # fmt: skip
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    save_png(fig, path)
    plt.close(fig)
    return ate
