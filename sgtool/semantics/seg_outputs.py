"""``sgtool seg``: a model's labels for every frame of a sequence, written as files.

Output folder::

    DIR/labels/000000.png    uint8 (uint16 past 255 classes) class ids, the folder format's
                             label layout, so DIR/labels can stand in a sequence's labels/
    DIR/overlay/000000.png   the frame blended 50/50 with its class colours
    DIR/classes.json         names and colours (the folder format's class list)
    DIR/report.json          frames, classes, seconds per frame; with GT labels the 2D mIoU
                             (pooled and per-frame mean) and per-class IoU
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.types import IGNORE_LABEL, Sequence
from sgtool.export.common import class_color_table
from sgtool.files import atomic_write_bytes, make_dirs
from sgtool.metrics.semantic import PerFrameMIoU
from sgtool.semantics.models.heads import SegModel
from sgtool.semantics.train import predict


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def segment_sequence(
    model: SegModel,
    seq: Sequence,
    out: Path,
    class_names: list[str],
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Predict every frame of ``seq`` into ``out`` (see the module docstring); return the report.

    Sequence labels are only compared against, never used for prediction, and only when the
    sequence's class names are the model's (the report says so otherwise).
    """
    out = Path(out)
    make_dirs(out / "labels")
    make_dirs(out / "overlay")
    num_classes = len(class_names)
    colors = [tuple(c) for c in (seq.classes.colors if seq.classes else [])]
    table = class_color_table(num_classes, colors if len(colors) >= num_classes else None)
    has_gt = seq.has_labels and list(seq.class_names or []) == list(class_names)
    per_frame = PerFrameMIoU(num_classes, ignore_index=IGNORE_LABEL) if has_gt else None
    dtype = np.uint8 if num_classes <= 255 else np.uint16
    model.eval()
    started = time.perf_counter()
    n = len(seq)
    for i in range(n):
        frame = seq[i]
        labels, _ = predict(model, frame)
        name = f"{i:06d}.png"
        _write_png(out / "labels" / name, labels.astype(dtype))
        rgb8 = (np.clip(frame.rgb, 0, 1) * 255).astype(np.float32)
        overlay = 0.5 * rgb8 + 0.5 * table[labels].astype(np.float32)
        _write_png(
            out / "overlay" / name, cv2.cvtColor(overlay.astype(np.uint8), cv2.COLOR_RGB2BGR)
        )
        if per_frame is not None and frame.labels is not None:
            per_frame.update(labels, frame.labels)
        if progress is not None:
            progress(i + 1, n)
    seconds = time.perf_counter() - started
    atomic_write_bytes(
        out / "classes.json",
        json.dumps(
            {
                "classes": [
                    {"id": c, "name": class_names[c], "color": [int(x) for x in table[c]]}
                    for c in range(num_classes)
                ]
            },
            indent=1,
        ).encode(),
    )
    report: dict = {
        "sequence": str(seq.path),
        "frames": n,
        "classes": class_names,
        "seconds_per_frame": seconds / max(n, 1),
    }
    if per_frame is not None and per_frame.global_cm.total:
        cm = per_frame.global_cm
        iou = cm.per_class_iou()
        report["miou_2d"] = cm.miou()
        report["miou_2d_per_frame"] = per_frame.mean()
        report["pixel_accuracy"] = cm.pixel_accuracy()
        report["per_class_iou"] = {
            class_names[c]: (None if np.isnan(iou[c]) else float(iou[c]))
            for c in range(num_classes)
        }
    if seq.has_labels and not has_gt:
        report["note"] = "the sequence's classes differ from the model's; no 2D mIoU"
    atomic_write_bytes(out / "report.json", json.dumps(report, indent=1).encode())
    return report
