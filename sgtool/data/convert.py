"""Write any readable sequence as a generic folder (docs/formats/folder.md), for `sgtool convert`.

The output is built in a hidden sibling folder and moved into place only when complete, so an
existing ``OUT`` is never left half-written: without ``overwrite`` an existing non-empty
``OUT`` is refused; with it the old folder is replaced in one rename at the end.

Layout written::

    OUT/camera.json       intrinsics of the frames as read (undistorted, registered), depth_scale
                          1000, fps, source (the recording and its format)
    OUT/rgb/000000.png    8-bit colour
    OUT/depth/000000.png  16-bit millimetres (0 = invalid; beyond 65.535 m -> 0)
    OUT/timestamps.txt    one time in seconds per frame (the recording's clock)
    OUT/poses.txt         camera-to-world per frame, when every frame has one
    OUT/labels/, classes.json, mesh.ply   when the source has them
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.types import IGNORE_LABEL, Sequence
from sgtool.errors import OutputError

log = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
#: stored label value of void pixels in converted labels/ (uint16)
LABEL_VOID = 65535


def check_target(out: Path, overwrite: bool) -> None:
    """OutputError when ``out`` may not be written (a file, or a non-empty folder without
    ``overwrite``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; give a folder to convert into")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputError(
            f"{out} already exists and is not empty; pass --overwrite to replace it "
            "or choose another folder"
        )


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OutputError(f"cannot write {path}; check the disk and the folder's permissions")


def convert_sequence(
    seq: Sequence,
    out: Path,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Write every frame of ``seq`` into the folder ``out``.

    Args:
        seq: an opened sequence (its selection and registration are what is written).
        out: the target folder.
        overwrite: replace an existing non-empty ``out``.
        progress: called as ``progress(frames written, total)``.

    Returns:
        summary: frames, out, camera (dict), poses (bool), labels (bool).
    """
    out = Path(out)
    check_target(out, overwrite)
    n = len(seq)
    parent = out.parent if str(out.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{out.name}.converting-{uuid.uuid4().hex[:8]}"
    try:
        (tmp / "rgb").mkdir(parents=True)
        (tmp / "depth").mkdir()
        poses: list[np.ndarray | None] = []
        stamps: list[float] = []
        labelled: set[int] = set()
        for i in range(n):
            f = seq[i]
            name = f"{i:06d}.png"
            rgb8 = np.round(np.clip(f.rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
            _write_png(tmp / "rgb" / name, cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
            mm = np.round(f.depth_m.astype(np.float64) * DEPTH_SCALE)
            mm[~np.isfinite(mm) | (mm < 0) | (mm > 65535)] = 0
            _write_png(tmp / "depth" / name, mm.astype(np.uint16))
            if f.labels is not None:
                labelled.add(i)
                (tmp / "labels").mkdir(exist_ok=True)
                lab = np.where(f.labels == IGNORE_LABEL, LABEL_VOID, f.labels).astype(np.uint16)
                _write_png(tmp / "labels" / name, lab)
            poses.append(f.c2w)
            stamps.append(float(f.timestamp))
            if progress is not None:
                progress(i + 1, n)
        has_labels = bool(labelled)
        cam = seq.camera
        for i in sorted(set(range(n)) - labelled) if has_labels else ():
            # the folder format needs a label image per frame: unlabelled frames are all void
            void = np.full((cam.height, cam.width), LABEL_VOID, dtype=np.uint16)
            _write_png(tmp / "labels" / f"{i:06d}.png", void)
        fps = 30.0
        if n > 1 and stamps[-1] > stamps[0]:
            fps = (n - 1) / (stamps[-1] - stamps[0])
        meta = {
            "width": cam.width,
            "height": cam.height,
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "depth_scale": DEPTH_SCALE,
            "fps": round(fps, 6),
            "source": {"path": str(seq.path), "format": seq.format_name},
        }
        if has_labels:
            meta["label_ignore"] = [LABEL_VOID]
        (tmp / "camera.json").write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / "timestamps.txt").write_text("".join(f"{t:.9f}\n" for t in stamps))
        with_pose = sum(p is not None for p in poses)
        if n and with_pose == n:
            (tmp / "poses.txt").write_text(
                "".join(" ".join(f"{x:.12g}" for x in p.ravel()) + "\n" for p in poses)
            )
        elif with_pose:
            log.warning(
                "%d of %d frames have a ground-truth pose; poses.txt needs one per frame and is "
                "not written",
                with_pose,
                n,
            )
        if seq.classes is not None:
            classes = [
                {"id": k, "name": name, "color": list(seq.classes.colors[k])}
                if k < len(seq.classes.colors)
                else {"id": k, "name": name}
                for k, name in enumerate(seq.classes.names)
            ]
            (tmp / "classes.json").write_text(json.dumps({"classes": classes}, indent=2) + "\n")
        if seq.mesh_path is not None:
            shutil.copyfile(seq.mesh_path, tmp / "mesh.ply")
        _replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "frames": n,
        "out": str(out),
        "camera": meta,
        "poses": bool(n and with_pose == n),
        "labels": has_labels,
    }


def _replace(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out``; an existing ``out`` is removed only afterwards."""
    if out.exists():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
