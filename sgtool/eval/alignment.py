"""Moving a run's map into the ground-truth frame (``sgtool compare --align``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: the ``--align`` modes of `sgtool compare`
ALIGN_MODES = ("first", "trajectory", "none")


def run_alignment(run_dir: Path, c2w: np.ndarray, mode: str) -> np.ndarray | None:
    """The 4x4 transform moving a run's mesh into the GT frame, or None (none / identity).

    ``first``: gt_c2w[0] @ inv(est_c2w[0]); ``trajectory``: the rigid least-squares fit of all
    estimated poses onto the ground truth (camera centres and the tips of their unit axes,
    Umeyama); both need RUN/trajectory_gt.txt (without it nothing is applied).

    Args:
        run_dir: the run folder (its trajectory_gt.txt is read).
        c2w: [N, 4, 4] the run's estimated camera-to-world poses.
        mode: one of :data:`ALIGN_MODES`.
    """
    from sgtool.errors import ConfigError
    from sgtool.run_folder import read_tum_trajectory

    if mode not in ALIGN_MODES:
        raise ConfigError(f"unknown --align {mode!r}; use one of {', '.join(ALIGN_MODES)}")
    path = Path(run_dir) / "trajectory_gt.txt"
    if mode == "none" or not path.is_file() or len(c2w) == 0:
        return None
    _, gt = read_tum_trajectory(path)
    n = min(len(gt), len(c2w))
    if n == 0:
        return None
    if mode == "first":
        T = gt[0] @ np.linalg.inv(c2w[0])  # noqa: N806
    else:
        from sgtool.metrics.trajectory import align_rigid

        # camera centres alone leave the rotation about a straight path undetermined, so
        # each pose also contributes the points 1 m along its three axes
        def pts(p: np.ndarray) -> np.ndarray:
            return np.concatenate([p[:, :3, 3]] + [p[:, :3, 3] + p[:, :3, j] for j in range(3)])

        rot, t, _ = align_rigid(pts(c2w[:n]), pts(gt[:n]))
        T = np.eye(4)  # noqa: N806
        T[:3, :3], T[:3, 3] = rot, t
    if np.allclose(T, np.eye(4), atol=1e-9):
        return None
    return T
