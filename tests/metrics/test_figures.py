"""trajectory.png: the ground-truth line stays visible over the estimate's dots (issue 31)."""

from __future__ import annotations

import numpy as np

from sgtool.metrics.figures import plot_trajectory, trajectory_figure


def test_ground_truth_line_is_drawn_over_the_estimate(tmp_path):
    t = np.linspace(0, 2 * np.pi, 200)
    gt = np.stack([np.cos(t), np.sin(t), 0.01 * t], 1)
    est = gt + 0.002  # a good estimate: its dots sit on the line
    err = np.linspace(0.1, 0.5, len(t))
    fig, ax = trajectory_figure(est, gt, err)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
    h = img.shape[0]
    dark = 0
    for x, y in ax.transData.transform(gt[5:-5:10, :2]):
        r, c = int(round(h - y)), int(round(x))
        patch = img[r - 1 : r + 2, c - 1 : c + 2].reshape(-1, 3)
        dark += bool((patch.max(1) < 60).any())  # the black line, not a viridis dot
    assert dark == len(gt[5:-5:10])
    plot_trajectory(tmp_path / "t.png", est, gt, err)
    assert (tmp_path / "t.png").read_bytes().startswith(b"\x89PNG")
