"""plots/*.png of a run (matplotlib, Agg):

trajectory.png      the same drawing as RUN/report/trajectory.png (sgtool.metrics.figures): top
                    view, ground truth a black line over the aligned estimate coloured by ATE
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
