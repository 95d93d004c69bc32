"""plots/*.png of a run: trajectory top view and per-frame curves (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _save(fig, path: Path) -> None:
    from sgtool.files import replace_into, temp_file

    tmp = temp_file(path.parent, prefix=f".{path.stem}.", suffix=".png")
    try:
        fig.savefig(tmp, dpi=110)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    replace_into(tmp, path)


def write_plots(out_dir: Path, pipeline, metrics: dict[str, Any]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    est = pipeline.estimated_c2w()[:, :3, 3]
    gt_idx = [i for i, g in enumerate(pipeline.gt_poses) if g is not None]
    fig, ax = plt.subplots(figsize=(5, 5))
    # top view: the two axes with the largest spread
    axes = np.argsort(-np.ptp(est, axis=0))[:2] if len(est) > 1 else np.array([0, 1])
    axes = np.sort(axes)
    names = "xyz"
    if len(gt_idx) >= 3:
        from sgtool.eval.trajectory import align_trajectory

        gt = np.stack([pipeline.gt_poses[i] for i in gt_idx])
        aligned, _ = align_trajectory(pipeline.estimated_c2w()[gt_idx], gt)
        ax.plot(gt[:, axes[0], 3], gt[:, axes[1], 3], "k-", label="ground truth")
        ax.plot(
            aligned[:, axes[0], 3], aligned[:, axes[1], 3], "r.-", ms=3, label="sgtool (aligned)"
        )
    else:
        ax.plot(est[:, axes[0]], est[:, axes[1]], "r.-", ms=3, label="sgtool")
    ax.set_xlabel(f"{names[axes[0]]} [m]")
    ax.set_ylabel(f"{names[axes[1]]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title("trajectory (top view)")
    fig.tight_layout()
    _save(fig, out_dir / "trajectory.png")
    written.append(out_dir / "trajectory.png")
    plt.close(fig)

    st = pipeline.stats
    idx = [s.index for s in st]
    panels = [
        ("seconds per frame", [s.seconds for s in st]),
        ("Gaussians", [s.num_gaussians for s in st]),
        ("tracking loss", [s.track_loss for s in st]),
    ]
    ate = metrics.get("_ate_per_frame_cm")
    if ate:
        panels.insert(0, ("ATE [cm]", [ate.get(i, np.nan) for i in idx]))
    fig, axs = plt.subplots(len(panels), 1, figsize=(7, 2.0 * len(panels)), sharex=True)
    for a, (title, ys) in zip(np.atleast_1d(axs), panels, strict=True):
        a.plot(idx, ys, ".-", ms=3)
        a.set_ylabel(title)
        a.grid(alpha=0.3)
    np.atleast_1d(axs)[-1].set_xlabel("frame")
    fig.tight_layout()
    _save(fig, out_dir / "per_frame.png")
    written.append(out_dir / "per_frame.png")
    plt.close(fig)

    pf = metrics.get("_per_frame")
    if pf:
        fig, axs = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
        for a, key in zip(axs, ("psnr_db", "ssim", "depth_l1_cm"), strict=True):
            xs = sorted(pf[key])
            a.plot(xs, [pf[key][x] for x in xs], "o-", ms=3)
            a.set_ylabel(key)
            a.grid(alpha=0.3)
        axs[-1].set_xlabel("frame")
        fig.tight_layout()
        _save(fig, out_dir / "render_metrics.png")
        written.append(out_dir / "render_metrics.png")
        plt.close(fig)
    return written
