"""``objects.json``: object instances of a run (written by the object extraction, issue #16).

Either a top-level list or ``{"objects": [...]}``; each instance::

    {"id": int, "class": int, "class_name": str, "centroid": [3],
     "aabb": {"min": [3], "max": [3]},
     "obb": {"centre": [3], "extent": [3], "rotation": [[3], [3], [3]]},
     "num_gaussians": int, "confidence": float}

The viewer needs ``id`` and a box (``obb`` preferred, else ``aabb``); the rest is optional.
Coordinates are world metres; ``extent`` is the full side lengths; ``rotation`` maps box axes
to world axes (columns are the box axes).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgtool.errors import RunFolderError

OBJECTS_JSON = "objects.json"


@dataclass
class ObjectBox:
    """One object instance as an oriented box in world coordinates (metres)."""

    id: int
    class_id: int  # -1 when the file gives none
    class_name: str
    centre: np.ndarray  # [3]
    extent: np.ndarray  # [3] full side lengths
    rotation: np.ndarray  # [3, 3] box axes (columns) in world coordinates
    confidence: float | None = None
    num_gaussians: int | None = None


def _vec(v, n: int, what: str, path: Path, i: int) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(n)
    except (TypeError, ValueError) as exc:
        raise RunFolderError(
            f"{path}: object {i}: {what} must be {n} numbers; rewrite the file"
        ) from exc
    if not np.isfinite(a).all():
        raise RunFolderError(f"{path}: object {i}: {what} has non-finite values; rewrite the file")
    return a


def _box(entry: dict, path: Path, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre [3], extent [3], rotation [3, 3]) from ``obb``, else from ``aabb``."""
    obb = entry.get("obb")
    if isinstance(obb, dict) and "extent" in obb:
        centre = _vec(obb.get("centre", obb.get("center")), 3, "obb.centre", path, i)
        extent = _vec(obb["extent"], 3, "obb.extent", path, i)
        rot = _vec(obb.get("rotation", np.eye(3)), 9, "obb.rotation", path, i).reshape(3, 3)
        u, _, vt = np.linalg.svd(rot)  # nearest rotation: tolerate rounding in the file
        rot = u @ vt
        if np.linalg.det(rot) < 0:
            rot = u @ np.diag([1.0, 1.0, -1.0]) @ vt
        return centre, np.abs(extent), rot
    aabb = entry.get("aabb")
    if isinstance(aabb, dict) and "min" in aabb and "max" in aabb:
        lo = _vec(aabb["min"], 3, "aabb.min", path, i)
        hi = _vec(aabb["max"], 3, "aabb.max", path, i)
        return (lo + hi) / 2, np.abs(hi - lo), np.eye(3)
    raise RunFolderError(f"{path}: object {i} has neither an obb nor an aabb; rewrite the file")


def load_objects(path: str | Path) -> list[ObjectBox]:
    """Read an ``objects.json`` (see the module docstring) into boxes.

    Raises:
        RunFolderError: unreadable JSON or an instance without a usable box.
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path}: not readable JSON ({exc}); rewrite or delete it") from exc
    items = obj.get("objects") if isinstance(obj, dict) else obj
    if not isinstance(items, list):
        raise RunFolderError(
            f'{path}: expected a list of objects or {{"objects": [...]}}; rewrite the file'
        )
    out = []
    for i, entry in enumerate(items):
        if not isinstance(entry, dict):
            raise RunFolderError(f"{path}: object {i} is not a JSON object; rewrite the file")
        centre, extent, rot = _box(entry, path, i)
        try:
            cls = int(entry.get("class", -1))
        except (TypeError, ValueError):
            cls = -1
        name = entry.get("class_name")
        conf = entry.get("confidence")
        ng = entry.get("num_gaussians")
        out.append(
            ObjectBox(
                id=int(entry.get("id", i)),
                class_id=cls,
                class_name=str(name) if name is not None else (f"class_{cls}" if cls >= 0 else ""),
                centre=centre,
                extent=extent,
                rotation=rot,
                confidence=float(conf) if isinstance(conf, int | float) else None,
                num_gaussians=int(ng) if isinstance(ng, int | float) else None,
            )
        )
    return out


def find_objects(run_dir: Path) -> Path | None:
    """RUN/objects.json, or RUN/objects/objects.json, or None."""
    for cand in (Path(run_dir) / OBJECTS_JSON, Path(run_dir) / "objects" / OBJECTS_JSON):
        if cand.is_file():
            return cand
    return None
