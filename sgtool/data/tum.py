"""TUM RGB-D benchmark sequences.

Layout (docs/formats/tum.md)::

    SEQ/rgb.txt          "timestamp rgb/<t>.png" per line (# comments)
    SEQ/depth.txt        "timestamp depth/<t>.png"; uint16 PNG, metres = value / 5000
    SEQ/groundtruth.txt  optional, "timestamp tx ty tz qx qy qz qw" camera-to-world

Frames are the colour images that have a depth image within ``max_gap`` seconds (the nearest
one; a depth image may serve two colour images, as the streams are not synchronised); each
frame's pose is the nearest ground-truth entry within ``max_gap`` (else None).
Intrinsics come from a preset (freiburg1/2/3, picked from the folder name or ``camera=``);
freiburg1/2 images are undistorted (colour bilinear, depth nearest-neighbour: the depth images
are registered to the colour camera, so the colour distortion applies to them too, and nearest
sampling never blends depths across edges).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from sgtool.data.base import FileSequence, FrameFiles
from sgtool.data.io import read_timestamped_lines
from sgtool.errors import ConfigError, DataError
from sgtool.geometry.camera import Camera

FORMAT = "tum"
DEPTH_SCALE = 5000.0
MAX_GAP_S = 0.02

#: official TUM RGB-D intrinsics (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)
PRESETS: dict[str, Camera] = {
    "freiburg1": Camera(
        640, 480, 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    ),
    "freiburg2": Camera(
        640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)
    ),
    "freiburg3": Camera(640, 480, 535.4, 539.2, 320.1, 247.6, None),
    # the ROS default, for sequences of none of the three Freiburg cameras
    "ros": Camera(640, 480, 525.0, 525.0, 319.5, 239.5, None),
}
_PRESET_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def is_tum(path: Path) -> bool:
    return (Path(path) / "rgb.txt").is_file() and (Path(path) / "depth.txt").is_file()


def preset_from_path(path: Path) -> str | None:
    """'freiburg1' for a folder named like 'rgbd_dataset_freiburg1_xyz' or 'tum_fr1_xyz'."""
    for part in (Path(path).resolve().name, *[p.name for p in Path(path).resolve().parents][:2]):
        m = _PRESET_RE.search(part)
        if m:
            return f"freiburg{m.group(1)}"
    return None


def quat_to_matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """[4, 4] float64 pose from translation [3] and a TUM quaternion (qx, qy, qz, qw)."""
    x, y, z, w = q_xyzw / np.linalg.norm(q_xyzw)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = t
    return m


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """-> timestamps [M] float64, c2w [M, 4, 4] float64."""
    rows = read_timestamped_lines(path, 7)
    ts = np.array([t for t, _ in rows], dtype=np.float64)
    poses = np.empty((len(rows), 4, 4))
    for i, (_, vals) in enumerate(rows):
        try:
            v = np.array([float(x) for x in vals])
        except ValueError:
            raise DataError(f"{path} entry {i + 1} holds a non-number; fix or remove it") from None
        if not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-9:
            raise DataError(
                f"{path} entry {i + 1} (timestamp {ts[i]:.6f}) holds a non-finite value or a zero "
                "quaternion; fix or remove it"
            )
        poses[i] = quat_to_matrix(v[:3], v[3:])
    return ts, poses


def _nearest(sorted_ts: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest entry of ``sorted_ts`` for each ``t`` and the absolute gap."""
    j = (
        np.clip(np.searchsorted(sorted_ts, t), 1, len(sorted_ts) - 1)
        if len(sorted_ts) > 1
        else (np.zeros(len(t), dtype=np.int64))
    )
    if len(sorted_ts) > 1:
        left = sorted_ts[j - 1]
        right = sorted_ts[j]
        j = np.where(np.abs(t - left) <= np.abs(right - t), j - 1, j)
    return j, np.abs(sorted_ts[j] - t)


class TumSequence(FileSequence):
    format_name = FORMAT


def open_tum(
    path: Path, *, camera: str | None = None, max_gap: float = MAX_GAP_S, **options
) -> TumSequence:
    """Open a TUM RGB-D sequence; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    warnings: list[str] = []
    if camera is None:
        camera = preset_from_path(path)
        if camera is None:
            camera = "ros"
            warnings.append(
                f"no freiburg1/2/3 in the folder name {path.name!r}; using the ROS default "
                "intrinsics (pass --camera freiburg1|freiburg2|freiburg3 to choose)"
            )
    if camera not in PRESETS:
        raise ConfigError(f"unknown TUM camera {camera!r}; use one of {', '.join(PRESETS)}")
    cam = PRESETS[camera]
    rgb = read_timestamped_lines(path / "rgb.txt", 1)
    depth = read_timestamped_lines(path / "depth.txt", 1)
    if not rgb or not depth:
        raise DataError(f"{path / ('rgb.txt' if not rgb else 'depth.txt')} lists no images")
    rgb.sort(key=lambda r: r[0])
    depth.sort(key=lambda r: r[0])
    t_rgb = np.array([t for t, _ in rgb])
    t_depth = np.array([t for t, _ in depth])
    jd, gap_d = _nearest(t_depth, t_rgb)
    keep = gap_d <= max_gap
    if (~keep).any():
        warnings.append(
            f"{int((~keep).sum())} of {len(rgb)} colour images have no depth image within "
            f"{max_gap * 1000:.0f} ms and are skipped"
        )
    if not keep.any():
        raise DataError(
            f"no colour image in {path / 'rgb.txt'} has a depth image within {max_gap * 1000:.0f} "
            "ms; check rgb.txt and depth.txt"
        )
    gt_file = path / "groundtruth.txt"
    c2w: list[np.ndarray | None] = [None] * len(rgb)
    if gt_file.is_file():
        ts_gt, poses = read_groundtruth(gt_file)
        order = np.argsort(ts_gt, kind="stable")
        ts_gt, poses = ts_gt[order], poses[order]
        if len(ts_gt):
            jg, gap_g = _nearest(ts_gt, t_rgb)
            ok = gap_g <= max_gap
            c2w = [poses[j] if o else None for j, o in zip(jg, ok, strict=True)]
            n_bad = int((~ok & keep).sum())
            if n_bad:
                warnings.append(
                    f"{n_bad} frames have no ground-truth pose within {max_gap * 1000:.0f} ms"
                )
    else:
        warnings.append("no groundtruth.txt; the sequence has no ground-truth poses")
    # timestamp gaps (dropped frames): more than 1.5x the median colour frame interval
    if len(t_rgb) > 2:
        dt = np.diff(t_rgb)
        big = dt > 1.5 * np.median(dt) + 1e-6
        if big.any():
            i = int(np.argmax(dt))
            warnings.append(
                f"{int(big.sum())} timestamp gaps in rgb.txt (largest {dt[i] * 1000:.0f} ms after "
                f"{t_rgb[i]:.6f})"
            )
    entries = []
    for k in np.flatnonzero(keep):
        entries.append(
            FrameFiles(
                rgb=path / rgb[k][1][0],
                depth=path / depth[jd[k]][1][0],
                timestamp=float(t_rgb[k]),
                source_index=int(k),
                c2w=c2w[k],
            )
        )
    seq = TumSequence(path, cam, entries, DEPTH_SCALE, **options)
    seq.preset = camera
    seq.warnings = warnings + seq.warnings
    return seq
