"""Figures shared by RUN/plots/ (`sgtool slam`) and RUN/report/ (`sgtool eval`): one drawing
per file name, matplotlib's Agg backend, PNGs written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from sgtool.files import atomic_write_bytes

#: axis labels of the per-frame metric keys (never the raw key)
METRIC_LABELS = {
    "psnr_db": "PSNR (dB)",
    "ssim": "SSIM",
    "ms_ssim": "MS-SSIM",
    "depth_l1_cm": "depth L1 (cm)",
    "miou": "mIoU (%)",
    "ate_cm": "ATE (cm)",
    "lpips": "LPIPS",
}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path) -> None:
    """Write ``fig`` to ``path`` (PNG, 110 dpi, tight box) atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())


def top_view_axes(points: np.ndarray) -> tuple[int, int]:
    """The two coordinate axes with the largest spread of ``points`` [T, 3] (sorted)."""
    spread = points.max(0) - points.min(0) if len(points) else np.ones(3)
    a, b = sorted(np.argsort(spread)[-2:].tolist())
    return int(a), int(b)


def plot_trajectory(
    path: Path,
    est: np.ndarray,  # [T, 3] camera centres, metres (aligned to gt when gt is given)
    gt: np.ndarray | None = None,  # [T, 3] ground-truth centres, or None
    err_cm: np.ndarray | None = None,  # [T] ATE per frame, or None
) -> None:
    """trajectory.png: top view (the two axes of largest spread), the estimate as points
    coloured by ATE (cm) when known, and the ground truth as a thin black line drawn over
    them (under the dots it was hidden wherever the estimate is close)."""
    plt = pyplot()
    fig, _ = trajectory_figure(est, gt, err_cm)
    save_png(fig, path)
    plt.close(fig)


#: drawing order: the estimate's dots below, the ground-truth line on top
EST_ZORDER, GT_ZORDER = 2, 4
GT_COLOR = "black"


def trajectory_figure(est: np.ndarray, gt: np.ndarray | None = None, err_cm=None):
    """The (figure, axes) of :func:`plot_trajectory` (same arguments), not saved."""
    plt = pyplot()
    a, b = top_view_axes(gt if gt is not None and len(gt) else est)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    if err_cm is not None and len(err_cm) == len(est):
        sc = ax.scatter(est[:, a], est[:, b], c=err_cm, cmap="viridis", s=14,
                        label="estimate (aligned)", zorder=EST_ZORDER)  # fmt: skip
        fig.colorbar(sc, ax=ax, label="ATE (cm)")
    else:
        ax.plot(est[:, a], est[:, b], ".-", color="C3", ms=4, label="estimate", zorder=EST_ZORDER)
    if gt is not None and len(gt):
        ax.plot(gt[:, a], gt[:, b], "-", color=GT_COLOR, lw=1.0, label="ground truth",
                zorder=GT_ZORDER)  # fmt: skip
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory, top view")
    return fig, ax
