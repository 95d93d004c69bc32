"""ATE over frame ranges of one run (loop-closure benchmarks: first lap vs second lap).

``align="all"``: the whole estimate is aligned once (rigidly, on every frame with ground
truth, as ``ate_rmse_cm`` is) and the error is then summarised per range, so a range's number
is its share of one trajectory's error, not the error of a range aligned on its own (which
would hide drift between the ranges). A drift that grows steadily is split evenly between the
ends by that alignment, so the first and second lap of a drifting run score alike.
``align="none"``: no alignment, for runs whose first pose is the ground truth's
(``tracking.use_gt_first_pose``, the synthetic recipe): the error then grows with the drift,
and a loop closure that pulls the second lap back onto the first shows as a smaller second-lap
number.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.errors import ConfigError, RunFolderError
from sgtool.metrics.trajectory import ate_errors

#: ``ate_over_ranges(align=...)``: one rigid alignment of the whole run, or none
ALIGNMENTS = ("all", "none")


def parse_range(text: str) -> tuple[int, int]:
    """``"300:600"`` -> (300, 600): frames 300..599; ``":300"`` / ``"300:"`` are open ends
    (0 and the number of frames; the end comes back as -1)."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else 0
        end = int(parts[1]) if parts[1] else -1
    except ValueError:
        raise ConfigError(f"frame range must be START:END (e.g. 300:600); got {text!r}") from None
    if start < 0 or (end != -1 and end <= start):
        raise ConfigError(f"frame range {text!r} must have 0 <= START < END")
    return start, end


def ate_over_ranges(
    est_c2w: np.ndarray,
    gt_c2w: np.ndarray,
    ranges: list[tuple[int, int]],
    frame_index: np.ndarray | None = None,
    align: str = "all",
) -> list[dict[str, float]]:
    """ATE (cm) of each frame range after one rigid alignment of the whole trajectory
    (``align="all"``) or of the raw estimate (``"none"``; see the module docstring).

    Args:
        est_c2w, gt_c2w: [T, 4, 4] estimated and ground-truth c2w of the same frames.
        ranges: (start, end) frame numbers, end exclusive (-1 = to the last frame).
        frame_index: [T] frame number of each row (default 0..T-1).

    Returns:
        per range: start, end, frames, rmse_cm, mean_cm, max_cm (NaN when the range has no
        frame).
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"unknown align {align!r}; use {' or '.join(ALIGNMENTS)}")
    err_cm = 100.0 * ate_errors(est_c2w, gt_c2w, align=align == "all")
    idx = np.arange(len(err_cm)) if frame_index is None else np.asarray(frame_index)
    out = []
    for start, end in ranges:
        end = int(idx.max()) + 1 if end == -1 else end
        e = err_cm[(idx >= start) & (idx < end)]
        nan = float("nan")
        out.append(
            {
                "start": int(start),
                "end": int(end),
                "frames": int(len(e)),
                "rmse_cm": float(np.sqrt(np.mean(e**2))) if len(e) else nan,
                "mean_cm": float(e.mean()) if len(e) else nan,
                "max_cm": float(e.max()) if len(e) else nan,
            }
        )
    return out


def run_trajectories(run_dir: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame numbers [T], estimate [T, 4, 4], ground truth [T, 4, 4]) of a run folder's
    ``trajectory.txt`` and ``trajectory_gt.txt``, matched by timestamp. The frame number of a
    row is its line in ``trajectory.txt`` (the processed-frame index)."""
    from sgtool.run_folder import read_tum_trajectory

    run_dir = Path(run_dir)
    est_path, gt_path = run_dir / "trajectory.txt", run_dir / "trajectory_gt.txt"
    for p in (est_path, gt_path):
        if not p.is_file():
            raise RunFolderError(f"{p}: missing; ATE needs a finished `sgtool slam` run with "
                                 "ground truth")  # fmt: skip
    t_est, est = read_tum_trajectory(est_path)
    t_gt, gt = read_tum_trajectory(gt_path)
    row_of = {round(float(t), 6): k for k, t in enumerate(t_gt)}
    keep = [(i, row_of[round(float(t), 6)]) for i, t in enumerate(t_est) if round(float(t), 6)
            in row_of]  # fmt: skip
    if len(keep) < 3:
        raise RunFolderError(f"{gt_path}: fewer than 3 frames match {est_path}'s timestamps")
    rows = np.array([i for i, _ in keep])
    return rows, est[rows], gt[np.array([k for _, k in keep])]
