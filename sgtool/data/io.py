"""Reading images, depth maps, label maps, pose files and class lists, with validation.

Every reader raises :class:`~sgtool.errors.DataError` naming the file when it is missing,
unreadable or of the wrong kind, so the CLI can print one line and exit 2.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.types import IGNORE_LABEL, ClassInfo
from sgtool.errors import DataError


def _imread(path: Path, flags: int, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} {path} does not exist; check the dataset folder")
    data = path.read_bytes()
    if _truncated(data):  # caught here: libpng would print "libpng error: ..." to stderr
        raise DataError(f"cannot read {what} {path}; the file is truncated (re-copy it)")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None or img.size == 0:
        raise DataError(f"cannot read {what} {path}; the file is corrupt or not an image")
    return img


def _truncated(data: bytes) -> bool:
    """A PNG without its closing IEND chunk, or a JPEG without its end-of-image marker
    (trailing zero padding allowed); other files are left to the decoder."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return b"IEND" not in data[-16:]
    if data.startswith(b"\xff\xd8"):
        return not data.rstrip(b"\x00").endswith(b"\xff\xd9")
    return False


def read_rgb(path: Path) -> np.ndarray:
    """Read a colour image.

    Returns:
        rgb: [H, W, 3] float32 in [0, 1] (grey images are replicated to three channels).
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED, "colour image")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.shape[2] != 3:
        raise DataError(f"colour image {path} has {img.shape[2]} channels; expected 1, 3 or 4")
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if rgb.dtype == np.uint8:
        return rgb.astype(np.float32) / 255.0
    if rgb.dtype == np.uint16:
        return rgb.astype(np.float32) / 65535.0
    raise DataError(f"colour image {path} has pixel type {rgb.dtype}; expected 8- or 16-bit")


def read_depth(path: Path, scale: float) -> np.ndarray:
    """Read a 16-bit depth PNG (or a float32 TIFF/EXR) and convert it to metres.

    Args:
        path: the depth image.
        scale: stored value per metre (6553.5 for Replica, 5000 for TUM, 1000 for ScanNet).

    Returns:
        depth_m: [H, W] float32 metres, 0 = invalid (NaN, inf and negative values become 0).
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED, "depth image")
    if img.ndim == 3:
        raise DataError(
            f"depth image {path} has {img.shape[2]} channels; expected a single-channel 16-bit PNG"
        )
    if img.dtype == np.uint8 or img.dtype == np.int8:
        raise DataError(f"depth image {path} is 8-bit; expected 16-bit PNG")
    if img.dtype not in (np.uint16, np.int16, np.float32, np.float64):
        raise DataError(f"depth image {path} has pixel type {img.dtype}; expected 16-bit PNG")
    depth = img.astype(np.float32) / np.float32(scale)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_labels(path: Path, ignore_values: tuple[int, ...] = ()) -> np.ndarray:
    """Read a single-channel 8- or 16-bit label PNG.

    Args:
        path: the label image.
        ignore_values: stored values that mean "no class"; they become ``IGNORE_LABEL`` (-1).

    Returns:
        labels: [H, W] int64 class ids.
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED, "label image")
    if img.ndim == 3:
        raise DataError(f"label image {path} has {img.shape[2]} channels; expected single-channel")
    if img.dtype not in (np.uint8, np.uint16, np.int32):
        raise DataError(f"label image {path} has pixel type {img.dtype}; expected 8/16-bit PNG")
    labels = img.astype(np.int64)
    for v in ignore_values:
        labels[labels == v] = IGNORE_LABEL
    return labels


def _parse_numbers(path: Path, lineno: int, line: str) -> list[float]:
    try:
        values = [float(x) for x in line.replace(",", " ").split()]
    except ValueError:
        raise DataError(
            f"{path} line {lineno} is malformed: {line.strip()[:60]!r}; expected numbers only"
        ) from None
    return values


def read_matrix_lines(path: Path, *, allow_inf_rows: bool = False) -> list[np.ndarray | None]:
    """Read a pose file with one row-major 4x4 matrix (16 numbers) per line.

    Blank lines and ``#`` comments are skipped. With ``allow_inf_rows``, a matrix holding
    -inf/inf/NaN is returned as None (ScanNet's invalid-pose marker); otherwise it is an error.

    Returns:
        list of [4, 4] float64 matrices (or None).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"pose file {path} does not exist; check the dataset folder")
    out: list[np.ndarray | None] = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        values = _parse_numbers(path, lineno, line)
        if len(values) == 12:
            values += [0.0, 0.0, 0.0, 1.0]
        if len(values) != 16:
            raise DataError(
                f"{path} line {lineno} has {len(values)} numbers; expected 16 "
                "(a row-major 4x4 camera-to-world matrix)"
            )
        m = np.array(values, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(m)):
            if allow_inf_rows:
                out.append(None)
                continue
            raise DataError(f"{path} line {lineno} holds non-finite numbers; fix or remove it")
        out.append(m)
    return out


def read_matrix_file(path: Path, *, allow_inf: bool = False) -> np.ndarray | None:
    """Read a text file holding one 4x4 (or 3x3) matrix as rows of numbers (ScanNet pose/K).

    Returns the [4, 4] (or [3, 3]) float64 matrix, or None when ``allow_inf`` and it is invalid.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"matrix file {path} does not exist; check the dataset folder")
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        rows.append(_parse_numbers(path, lineno, line))
    if len(rows) not in (3, 4) or any(len(r) != len(rows) for r in rows):
        raise DataError(f"{path} does not hold a 4x4 or 3x3 matrix; expected rows of numbers")
    m = np.array(rows, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        if allow_inf:
            return None
        raise DataError(f"{path} holds non-finite numbers; fix or remove it")
    return m


def read_timestamped_lines(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    """Read a TUM-style list ``timestamp value...``; ``#`` comments skipped.

    Returns (timestamp, the other fields) per line; ``columns`` is the number of fields expected
    after the timestamp (a file name: 1; a pose: 7).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path} does not exist; check the dataset folder")
    out = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != columns + 1:
            raise DataError(
                f"{path} line {lineno} has {len(parts)} fields; expected {columns + 1} "
                "(timestamp and values)"
            )
        try:
            t = float(parts[0])
        except ValueError:
            raise DataError(
                f"{path} line {lineno} starts with {parts[0]!r}, not a timestamp"
            ) from None
        if not math.isfinite(t):
            raise DataError(f"{path} line {lineno} has a non-finite timestamp; fix or remove it")
        out.append((t, parts[1:]))
    return out


def read_classes(path: Path) -> tuple[ClassInfo, tuple[int, ...]]:
    """Read a ``classes.json``.

    Accepted shapes: ``{"classes": [{"id": 0, "name": "floor", "color": [r, g, b]}, ...],
    "ignore_value": 255}`` or ``{"names": [...], "colors": [[r, g, b], ...]}``. Ids must be
    0..C-1.

    Returns:
        (ClassInfo, stored label values that mean "no class").
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read class list {path}: {exc}; expected JSON") from None
    ignore = d.get("ignore_value", d.get("label_ignore_value"))
    ignore_values = (int(ignore),) if ignore is not None else ()
    try:
        if "classes" in d:
            entries = sorted(d["classes"], key=lambda c: int(c["id"]))
            ids = [int(c["id"]) for c in entries]
            if ids != list(range(len(ids))):
                raise DataError(f"class ids in {path} must be 0..{len(ids) - 1}; got {ids}")
            names = [str(c["name"]) for c in entries]
            colors = [tuple(int(x) for x in c.get("color", (0, 0, 0))) for c in entries]
        else:
            names = [str(n) for n in d["names"]]
            colors = [tuple(int(x) for x in c) for c in d.get("colors", [])]
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"class list {path} is malformed ({exc}); see docs/formats/") from None
    return ClassInfo(names=names, colors=colors), ignore_values


def read_json(path: Path, what: str) -> dict:
    """Read a JSON object; errors name the file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read {what} {path}: {exc}; expected a JSON object") from None
    if not isinstance(d, dict):
        raise DataError(f"{what} {path} must hold a JSON object")
    return d
