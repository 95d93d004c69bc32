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
    """trajectory.png: top view (the two axes of largest spread), ground truth as a grey line,
    the estimate as points coloured by ATE (cm) when known."""
    plt = pyplot()
    a, b = top_view_axes(gt if gt is not None and len(gt) else est)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    if gt is not None and len(gt):
        ax.plot(gt[:, a], gt[:, b], "-", color="0.6", lw=2, label="ground truth")
    if err_cm is not None and len(err_cm) == len(est):
        sc = ax.scatter(est[:, a], est[:, b], c=err_cm, cmap="viridis", s=14,
                        label="estimate (aligned)", zorder=3)  # fmt: skip
        fig.colorbar(sc, ax=ax, label="ATE (cm)")
    else:
        ax.plot(est[:, a], est[:, b], ".-", color="C3", ms=4, label="estimate", zorder=3)
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory, top view")
    save_png(fig, path)
    plt.close(fig)
