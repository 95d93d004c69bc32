"""Image outputs of ``sgtool render``: colour, 16-bit depth, depth preview, labels, mp4.

Layout of ``--out DIR`` (one file per pose, numbered 00000, 00001, ...):

    DIR/rgb/00000.png         8-bit colour
    DIR/depth/00000.png       16-bit depth, value = metres x depth_scale (default 1000 = mm;
                              6553.5 = Replica's convention); 0 where the map is transparent
                              (silhouette < 0.5) or beyond 65535 / depth_scale metres
    DIR/depth_vis/00000.png   colour-mapped depth preview (turbo, near = blue)
    DIR/labels/00000.png      class colours (when the run has semantics); black = empty
    DIR/labels_id/00000.png   class ids, 8-bit (16-bit with >= 255 classes); 255 (65535) = empty
    DIR/poses.txt             the rendered c2w poses, TUM format (timestamp = pose number)
    DIR/rgb.mp4, depth_vis.mp4, labels.mp4   with --mp4 (OpenCV, mp4v codec)
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from sgtool.eval.views import class_palette, colorize_labels, render_view, run_renderer
from sgtool.geometry.camera import Camera
from sgtool.run_folder import Run, atomic_write_bytes, write_tum_trajectory

log = logging.getLogger(__name__)

#: silhouette below which a rendered pixel counts as empty in the depth PNG
EMPTY_SILHOUETTE = 0.5


def _up_vector(c2w: np.ndarray) -> np.ndarray:
    """Mean camera 'up' (-y in OpenCV) over poses [T, 4, 4], normalised."""
    up = -c2w[:, :3, 1].mean(0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[4, 4] OpenCV c2w (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / max(np.linalg.norm(z), 1e-9)
    x = np.cross(-up, z)
    if np.linalg.norm(x) < 1e-6:  # looking straight along up: pick any sideways axis
        x = np.cross(np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    p = np.eye(4)
    p[:3, 0], p[:3, 1], p[:3, 2], p[:3, 3] = x, y, z, eye
    return p


def orbit_poses(run: Run, n: int) -> np.ndarray:
    """[n, 4, 4] c2w poses on a circle around the map centre, in the run's world frame.

    Centre: median of the Gaussian centres. Up: the mean camera up of the estimated poses.
    The circle lies at the cameras' mean height above the centre, with radius the median
    horizontal distance of the cameras from the centre (1 m if that is ~0), starting at the
    first camera's bearing; every pose looks at the centre.
    """
    if n < 1:
        raise ValueError(f"orbit needs at least 1 pose, got {n}")
    c2w = np.asarray(run.c2w, dtype=np.float64)
    cams = c2w[:, :3, 3]
    centre = (
        np.median(run.map.means.detach().cpu().numpy().astype(np.float64), axis=0)
        if len(run.map)
        else cams.mean(0)
    )
    up = _up_vector(c2w)
    rel = cams - centre
    height = float((rel @ up).mean())
    horiz = rel - np.outer(rel @ up, up)
    radius = float(np.median(np.linalg.norm(horiz, axis=1)))
    if radius < 1e-3:
        radius = 1.0
    e1 = horiz[0] if np.linalg.norm(horiz[0]) > 1e-6 else np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(up, [0.0, 1.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    out = []
    for k in range(n):
        th = 2 * np.pi * k / n
        eye = centre + height * up + radius * (np.cos(th) * e1 + np.sin(th) * e2)
        out.append(look_at(eye, centre, up))
    return np.stack(out)


def _png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def depth_to_png16(depth_m: np.ndarray, silhouette: np.ndarray, depth_scale: float) -> np.ndarray:
    """[H, W] metres -> uint16 (metres x depth_scale), 0 where empty or out of range."""
    v = np.round(depth_m.astype(np.float64) * depth_scale)
    bad = (silhouette < EMPTY_SILHOUETTE) | ~np.isfinite(v) | (v < 0) | (v > 65535)
    v[bad] = 0
    return v.astype(np.uint16)


def depth_preview(depth_png: np.ndarray) -> np.ndarray:
    """uint16 depth -> BGR uint8 turbo preview (2nd-98th percentile of valid pixels)."""
    valid = depth_png > 0
    out = np.zeros(depth_png.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth_png[valid], [2, 98])
    norm = np.clip((depth_png.astype(np.float64) - lo) / max(hi - lo, 1e-9), 0, 1)
    col = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = col[valid]
    return out


def write_views(
    run: Run,
    poses: np.ndarray,  # [K, 4, 4] c2w in the run's world frame
    out: str | Path,
    *,
    depth_scale: float = 1000.0,
    mp4: bool = False,
    fps: float = 10.0,
    backend: str = "auto",
    device: torch.device | str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    camera: Camera | None = None,
) -> dict[str, int]:
    """Render ``poses`` and write the files listed in the module docstring; returns counts.

    ``camera``: intrinsics and size of the images (default: the run's, the SLAM resolution)."""
    out = Path(out)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if depth_scale <= 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    n_classes = run.classifier.out_features if run.classifier is not None else 0
    palette = class_palette(run, n_classes) if n_classes else None
    dirs = ["rgb", "depth", "depth_vis"] + (["labels", "labels_id"] if palette is not None else [])
    for d in dirs:
        (out / d).mkdir(parents=True, exist_ok=True)
    videos: dict[str, list[np.ndarray]] = {"rgb": [], "depth_vis": [], "labels": []}
    cache: dict = {}
    renderer = run_renderer(run, backend, device)
    for k, pose in enumerate(poses):
        v = render_view(run, pose, camera=camera, renderer=renderer, _cache=cache)
        name = f"{k:05d}.png"
        rgb8 = cv2.cvtColor((v.rgb * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        d16 = depth_to_png16(v.depth, v.silhouette, depth_scale)
        dvis = depth_preview(d16)
        _png(out / "rgb" / name, rgb8)
        _png(out / "depth" / name, d16)
        _png(out / "depth_vis" / name, dvis)
        frames = {"rgb": rgb8, "depth_vis": dvis}
        if palette is not None and v.labels is not None:
            labels = np.where(v.silhouette < EMPTY_SILHOUETTE, -1, v.labels)
            lab = cv2.cvtColor(colorize_labels(labels, palette), cv2.COLOR_RGB2BGR)
            _png(out / "labels" / name, lab)
            empty_id = 255 if n_classes < 255 else 65535
            ids = np.where(labels < 0, empty_id, labels)
            ids = ids.astype(np.uint8 if n_classes < 255 else np.uint16)
            _png(out / "labels_id" / name, ids)
            frames["labels"] = lab
        if mp4:
            for key, img in frames.items():
                videos[key].append(img)
        if progress is not None:
            progress(k + 1, len(poses))
    write_tum_trajectory(out / "poses.txt", [float(k) for k in range(len(poses))], poses)
    counts = {"poses": len(poses)}
    if mp4:
        for key, imgs in videos.items():
            if imgs:
                write_mp4(out / f"{key}.mp4", imgs, fps)
                counts[f"{key}.mp4"] = len(imgs)
    return counts


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """Write BGR uint8 frames to ``path`` (mp4v) through a temp file and a rename."""
    from sgtool.errors import SgtoolError

    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise SgtoolError(f"{path}: OpenCV cannot write mp4 here; drop --mp4 and use the PNGs")
    try:
        for f in frames:
            writer.write(f)
    finally:
        writer.release()
    tmp.replace(path)
