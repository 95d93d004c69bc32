"""Helpers every exporter shares: atomic PLY writes, class legends and palettes."""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sgtool.files import replace_dir_atomic  # noqa: F401 - re-exported for the exporters
from sgtool.run_folder import atomic_write_bytes, write_json

#: vertex colour of points / vertices without a class (label -1)
UNLABELLED_COLOR = (128, 128, 128)
#: PLY comment prefix that carries the class names as a JSON list
CLASSES_COMMENT = "sgtool classes "
CLASSES_JSON = "classes.json"


def write_ply_atomic(path: Path, elements: list, comments: Sequence[str] = ()) -> None:
    """Write plyfile ``elements`` as binary little-endian PLY to ``path`` (temp + rename)."""
    from plyfile import PlyData

    buf = io.BytesIO()
    PlyData(elements, text=False, byte_order="<", comments=list(comments)).write(buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def classes_comment(class_names: Sequence[str] | None) -> list[str]:
    """The PLY comment lines that carry ``class_names`` (one line; ASCII JSON), or []."""
    if not class_names:
        return []
    return [CLASSES_COMMENT + json.dumps(list(class_names), ensure_ascii=True)]


def class_names_from_comments(comments: Sequence[str]) -> list[str] | None:
    """Inverse of :func:`classes_comment`; None when no such comment is present."""
    for c in comments:
        if c.startswith(CLASSES_COMMENT):
            try:
                names = json.loads(c[len(CLASSES_COMMENT) :])
            except json.JSONDecodeError:
                return None
            if isinstance(names, list):
                return [str(n) for n in names]
    return None


def palette(num_classes: int) -> list[tuple[int, int, int]]:
    """A deterministic, well-spread colour per class id (golden-ratio hues), uint8 RGB."""
    import colorsys

    out = []
    for i in range(num_classes):
        r, g, b = colorsys.hsv_to_rgb((i * 0.618033988749895) % 1.0, 0.65, 0.95)
        out.append((int(r * 255), int(g * 255), int(b * 255)))
    return out


def class_color_table(num_classes: int, class_colors: Sequence[Sequence[int]] | None) -> np.ndarray:
    """[C + 1, 3] uint8 table: row c is class c's colour, the last row the unlabelled grey.

    Index it with ``labels`` where -1 picks the last row (numpy negative indexing).
    """
    colors = list(class_colors or [])
    if len(colors) < num_classes:
        colors = colors + palette(num_classes)[len(colors) :]
    table = np.asarray([tuple(c)[:3] for c in colors[:num_classes]] + [UNLABELLED_COLOR])
    return table.astype(np.uint8).reshape(-1, 3)


def label_colors(
    labels: np.ndarray,  # [N] int, -1 = unlabelled
    num_classes: int,
    class_colors: Sequence[Sequence[int]] | None,
) -> np.ndarray:
    """[N, 3] uint8 class colours of ``labels`` (grey for -1 or ids outside 0..C-1)."""
    labels = np.asarray(labels, dtype=np.int64)
    c = max(num_classes, int(labels.max()) + 1 if labels.size else 0)
    table = class_color_table(c, class_colors)
    idx = np.where((labels >= 0) & (labels < c), labels, -1)
    return table[idx]


def write_classes_json(
    path: Path,
    class_names: Sequence[str] | None,
    class_colors: Sequence[Sequence[int]] | None,
    num_classes: int | None = None,
) -> None:
    """Write the class legend: ``{"names", "colors", "ignore_label", "unlabelled_color"}``."""
    names = list(class_names or [])
    n = max(len(names), num_classes or 0)
    names += [f"class_{i}" for i in range(len(names), n)]
    table = class_color_table(n, class_colors)
    write_json(
        Path(path),
        {
            "names": names,
            "colors": [[int(x) for x in row] for row in table[:n]],
            "ignore_label": -1,
            "unlabelled_color": list(UNLABELLED_COLOR),
        },
    )


def read_classes_json(path: Path) -> list[str] | None:
    """Class names by id from a classes.json, None if absent or unreadable.

    Understands the export legend (``{"names": [...]}``), a dataset's / ``sgtool synth``'s
    ``{"classes": [{"id", "name"}, ...]}`` and a plain list of names.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if isinstance(obj, dict) and isinstance(obj.get("classes"), list):
        entries = [c for c in obj["classes"] if isinstance(c, dict) and "name" in c]
        try:
            by_id = {int(c.get("id", i)): str(c["name"]) for i, c in enumerate(entries)}
        except (TypeError, ValueError):
            return None
        if not by_id or min(by_id) < 0:
            return None
        return [by_id.get(i, f"class_{i}") for i in range(max(by_id) + 1)]
    names = obj.get("names") if isinstance(obj, dict) else obj
    return [str(n) for n in names] if isinstance(names, list) else None
