"""Occupancy maps in the ROS ``map_server`` format: an 8-bit PGM (P5) and a YAML file.

Written like ROS's ``map_saver`` in trinary mode: occupied = 0 (black), free = 254 (white),
unknown = 205; ``negate: 0``, ``occupied_thresh: 0.65``, ``free_thresh: 0.196``. map_server
computes p = (255 - value) / 255 and calls a cell occupied if p > occupied_thresh, free if
p < free_thresh, else unknown: 0 -> 1.0 occupied, 254 -> 0.004 free, 205 -> 0.196078 unknown
(just above 0.196, as in map_saver's own files). Row 0 of the image is the top (largest y);
``origin: [x, y, yaw]`` is the pose of the lower-left pixel's corner in the map frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgtool.errors import DataError
from sgtool.run_folder import atomic_write_bytes, atomic_write_text

OCCUPIED, FREE, UNKNOWN = 0, 254, 205  # PGM values
#: occupancy codes of the in-memory grid (nav_msgs/OccupancyGrid style)
CODE_UNKNOWN, CODE_FREE, CODE_OCCUPIED = -1, 0, 100
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


@dataclass
class RosMap:
    """A parsed map.yaml + its image: codes [rows, cols] int8 (-1 / 0 / 100), image order."""

    image: Path
    resolution: float
    origin: tuple[float, float, float]
    negate: int
    occupied_thresh: float
    free_thresh: float
    mode: str
    codes: np.ndarray


def write_pgm(path: Path, values: np.ndarray) -> None:
    """Binary PGM (P5), maxval 255, of ``values`` [rows, cols] uint8 (atomic)."""
    values = np.ascontiguousarray(values, dtype=np.uint8)
    h, w = values.shape
    atomic_write_bytes(Path(path), f"P5\n{w} {h}\n255\n".encode("ascii") + values.tobytes())


def read_pgm(path: Path) -> np.ndarray:
    """[rows, cols] uint8 of a binary P5 PGM with maxval <= 255 (comments allowed)."""
    data = Path(path).read_bytes()
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    if fields[0] != b"P5":
        raise DataError(f"{path}: not a binary PGM (P5)")
    w, h, maxval = (int(f) for f in fields[1:])
    if maxval > 255:
        raise DataError(f"{path}: 16-bit PGM not supported")
    pix = np.frombuffer(data[pos + 1 : pos + 1 + w * h], dtype=np.uint8)
    if pix.size != w * h:
        raise DataError(f"{path}: truncated PGM ({pix.size} of {w * h} pixels)")
    return pix.reshape(h, w)


def write_ros_map(
    folder: Path,
    codes: np.ndarray,
    origin_xy: tuple[float, float],
    resolution: float,
    name: str = "map",
) -> tuple[Path, Path]:
    """Write ``folder/name.pgm`` + ``folder/name.yaml`` of ``codes`` [rows, cols] (-1/0/100)."""
    codes = np.asarray(codes)
    img = np.full(codes.shape, UNKNOWN, dtype=np.uint8)
    img[codes == CODE_FREE] = FREE
    img[codes == CODE_OCCUPIED] = OCCUPIED
    pgm = Path(folder) / f"{name}.pgm"
    yml = Path(folder) / f"{name}.yaml"
    write_pgm(pgm, img)
    atomic_write_text(
        yml,
        f"image: {pgm.name}\n"
        "mode: trinary\n"
        f"resolution: {resolution:.6f}\n"
        f"origin: [{origin_xy[0]:.6f}, {origin_xy[1]:.6f}, 0.000000]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n",
    )
    return pgm, yml


def _parse_yaml(text: str, path: Path) -> dict:
    """The flat ``key: value`` YAML of map_server (lists in [ ]); no PyYAML needed."""
    out: dict = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise DataError(f"{path}: not a map_server YAML line: {line!r}")
        k, v = (s.strip() for s in line.split(":", 1))
        if v.startswith("["):
            out[k] = [float(x) for x in v.strip("[]").split(",") if x.strip()]
        else:
            out[k] = v.strip("'\"")
    return out


def read_ros_map(yaml_path: str | Path) -> RosMap:
    """Load a map.yaml and its image the way map_server does (trinary / negate / thresholds)."""
    yaml_path = Path(yaml_path)
    try:
        y = _parse_yaml(yaml_path.read_text(), yaml_path)
        image = Path(y["image"])
        image = image if image.is_absolute() else yaml_path.parent / image
        res = float(y["resolution"])
        ox, oy, oyaw = (float(v) for v in y["origin"])
        negate = int(y.get("negate", 0))
        occ_t = float(y.get("occupied_thresh", OCCUPIED_THRESH))
        free_t = float(y.get("free_thresh", FREE_THRESH))
        mode = str(y.get("mode", "trinary"))
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(f"{yaml_path}: not a map_server map.yaml ({exc})") from exc
    pix = read_pgm(image).astype(np.float64)
    p = pix / 255.0 if negate else (255.0 - pix) / 255.0
    codes = np.full(pix.shape, CODE_UNKNOWN, dtype=np.int8)
    codes[p > occ_t] = CODE_OCCUPIED
    codes[p < free_t] = CODE_FREE
    return RosMap(image, res, (ox, oy, oyaw), negate, occ_t, free_t, mode, codes)
