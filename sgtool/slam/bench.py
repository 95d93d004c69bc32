"""``sgtool bench slam``: sgtool and a classical peer on the same frames, one row each.

Both systems see the frames the config selects (``data.start`` / ``stride`` / ``max_frames``);
sgtool at its SLAM resolution, the peer (Open3D frame-to-frame RGB-D odometry) at the full
resolution it normally uses. Each row's ``seconds`` is the wall time of the whole loop,
reading and decoding the images included (no checkpoints, no evaluation), and the ATE of both
comes from :func:`sgtool.metrics.trajectory.ate` (rigid alignment, no scale), so the ratios of
two rows of one call are measured on one machine at one time.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from sgtool.config import SlamConfig
from sgtool.data.types import Sequence

#: systems ``bench_slam`` can run next to sgtool
PEERS = ("open3d",)


def selected_ids(cfg: SlamConfig, n: int) -> list[int]:
    """Indices of the frames ``cfg.data`` selects from a sequence of ``n`` frames."""
    d = cfg.data
    ids = list(range(d.start, n, d.stride))
    return ids[: d.max_frames] if d.max_frames else ids


def _row(system: str, seq: Sequence, est: np.ndarray, gt: list, seconds: float) -> dict:
    from sgtool.slam.metrics import trajectory_metrics

    n = len(est)
    tm = trajectory_metrics(est, gt)
    return {
        "system": system,
        "sequence": seq.name,
        "frames": n,
        "seconds": round(seconds, 3),
        "seconds_per_frame": round(seconds / n, 4) if n else math.nan,
        "ate_rmse_cm": tm.get("ate_rmse_cm", math.nan),
        "ate_max_cm": tm.get("ate_max_cm", math.nan),
    }


def bench_sgtool(cfg: SlamConfig, seq: Sequence) -> dict[str, Any]:
    """Run the SLAM pipeline over the selected frames; the row plus tracking failures.

    ``seq`` opened otherwise than ``cfg.data`` says (the peer's full-resolution sequence) is
    reopened from its path at the SLAM resolution and selection."""
    from sgtool.errors import ConfigError
    from sgtool.slam.frames import check_opened, open_slam_sequence
    from sgtool.slam.pipeline import SlamPipeline

    if cfg.semantics.source == "gt" and not seq.class_names:
        cfg.semantics.source = "none"
    try:
        check_opened(seq, cfg.data)
    except ConfigError:  # the peer's full-resolution sequence: reopen it as SLAM does
        seq = open_slam_sequence(seq.path, seq.format_name or None, cfg.data)
    pipe = SlamPipeline(cfg, seq)
    t0 = time.perf_counter()
    pipe.run(None)
    seconds = time.perf_counter() - t0
    row = _row("sgtool", seq, pipe.estimated_c2w(), pipe.gt_poses, seconds)
    row["resolution"] = [pipe.camera.width, pipe.camera.height]
    row["track_failures"] = sum(1 for s in pipe.stats if s.track_failed)
    row["track_recovered"] = sum(1 for s in pipe.stats if s.track_recovered)
    return row


def bench_open3d(cfg: SlamConfig, seq: Sequence, depth_max_m: float = 4.0) -> dict[str, Any]:
    """Open3D frame-to-frame RGB-D odometry (hybrid term, default options, full resolution)
    chained from the first frame's ground-truth pose (identity without one); a frame whose
    odometry fails keeps the previous pose, as ``shared/tools/o3d_odometry_baseline.py``."""
    from sgtool.slam.odometry import legacy_rgbd_odometry

    ids = selected_ids(cfg, len(seq))
    t0 = time.perf_counter()
    prev = seq[ids[0]]
    pose = prev.c2w.copy() if prev.c2w is not None else np.eye(4)
    est, gt, fails = [pose.copy()], [prev.c2w], 0
    for j in ids[1:]:
        cur = seq[j]
        res = legacy_rgbd_odometry(
            cur.rgb, cur.depth_m, prev.rgb, prev.depth_m, seq.camera, depth_max_m
        )
        fails += not res.ok
        pose = pose @ res.source_to_target
        est.append(pose.copy())
        gt.append(cur.c2w)
        prev = cur
    seconds = time.perf_counter() - t0
    row = _row("open3d", seq, np.stack(est), gt, seconds)
    row["resolution"] = [seq.camera.width, seq.camera.height]
    row["track_failures"] = fails
    return row


def bench_slam(cfg: SlamConfig, seq: Sequence, peers: list[str] | None = None) -> list[dict]:
    """sgtool's row, then one per peer; sgtool's row gets ``ate_ratio_vs_<peer>`` and
    ``time_ratio_vs_<peer>`` (sgtool / peer) for every peer measured in this call."""
    rows = [bench_sgtool(cfg, seq)]
    for p in peers or []:
        if p == "open3d":
            rows.append(bench_open3d(cfg, seq))
    ours = rows[0]
    for r in rows[1:]:
        for key, name in (("ate_rmse_cm", "ate_ratio"), ("seconds_per_frame", "time_ratio")):
            a, b = ours[key], r[key]
            ok = isinstance(a, float) and isinstance(b, float) and b > 0 and math.isfinite(a)
            ours[f"{name}_vs_{r['system']}"] = round(a / b, 3) if ok else math.nan
    return rows
