"""Decoding speed of sequences (`sgtool bench read`): open and read frames, timed."""

from __future__ import annotations

import time
from pathlib import Path


def bench_read(
    paths: list[Path], *, frames: int = 20, downscale: float = 1.0, register_depth: bool = True
) -> list[dict]:
    """Open each sequence and read its first ``frames`` frames (after one untimed warm-up read,
    so per-camera caches such as the undistortion rays are built outside the timing).

    Returns:
        one dict per path: sequence, format, frames, resolution [w, h], open_seconds,
        frames_per_second, speed_vs_first (frames/s relative to the first path's).
    """
    from sgtool.data import open_sequence

    rows = []
    for p in paths:
        t0 = time.perf_counter()
        seq = open_sequence(p, downscale=downscale, register_depth=register_depth)
        t_open = time.perf_counter() - t0
        n = min(frames, len(seq))
        seq[0]
        t0 = time.perf_counter()
        for i in range(n):
            seq[i]
        dt = time.perf_counter() - t0
        rows.append(
            {
                "sequence": str(p),
                "format": seq.format_name,
                "frames": n,
                "resolution": [seq.camera.width, seq.camera.height],
                "open_seconds": t_open,
                "frames_per_second": n / dt if dt > 0 else float("inf"),
            }
        )
    for r in rows:
        r["speed_vs_first"] = r["frames_per_second"] / rows[0]["frames_per_second"]
    return rows
