"""COLMAP sparse model of a run, written with pycolmap (binary format).

The folder holds ``cameras.bin``, ``images.bin``, ``points3D.bin`` (and pycolmap 3.12+'s
``rigs.bin``, ``frames.bin``) and reads back with ``pycolmap.Reconstruction(folder)``:

* one ``PINHOLE`` camera (fx, fy, cx, cy) at the SLAM resolution. COLMAP puts pixel centres at
  +0.5 (the image's top-left corner is (0, 0)); sgtool puts them at integers, so the written
  principal point is sgtool's cx + 0.5, cy + 0.5.
* one image per estimated pose, named ``frame_000123.png`` (the frame index), with
  ``cam_from_world`` = the estimated w2c (OpenCV camera axes, as COLMAP's).
* one 3D point per Gaussian centre with its colour (uint8) and an empty track (no 2D
  observations: the poses do not come from feature matching).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from sgtool.files import replace_dir_atomic, temp_dir
from sgtool.geometry.camera import Camera

#: the COLMAP principal point is sgtool's plus this (pixel-centre conventions differ)
COLMAP_PIXEL_OFFSET = 0.5


def image_name(index: int) -> str:
    return f"frame_{index:06d}.png"


def build_reconstruction(
    camera: Camera,
    c2w: np.ndarray,  # [T, 4, 4] camera-to-world
    points: np.ndarray,  # [N, 3] metres
    colors: np.ndarray,  # [N, 3] uint8
    frame_indices: list[int] | None = None,
):
    """A ``pycolmap.Reconstruction`` with one PINHOLE camera, T posed images and N points."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE",
        width=int(camera.width),
        height=int(camera.height),
        params=[
            float(camera.fx),
            float(camera.fy),
            float(camera.cx) + COLMAP_PIXEL_OFFSET,
            float(camera.cy) + COLMAP_PIXEL_OFFSET,
        ],
        camera_id=1,
    )
    rec.add_camera_with_trivial_rig(cam)
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    indices = frame_indices if frame_indices is not None else list(range(len(c2w)))
    for image_id, (idx, pose) in enumerate(zip(indices, c2w, strict=True), start=1):
        w2c = np.linalg.inv(pose)
        img = pycolmap.Image(name=image_name(idx), camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(w2c[:3, :]))
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    for p, c in zip(points, colors, strict=True):
        rec.add_point3D(p, pycolmap.Track(), c)
    return rec


def write_colmap_model(
    out_dir: str | Path,
    camera: Camera,
    c2w: np.ndarray,  # [T, 4, 4]
    points: np.ndarray,  # [N, 3]
    colors: np.ndarray,  # [N, 3] uint8
    frame_indices: list[int] | None = None,
) -> Path:
    """Write the model folder ``out_dir`` (built in a temp folder, then renamed into place)."""
    out_dir = Path(out_dir)
    rec = build_reconstruction(camera, c2w, points, colors, frame_indices)
    tmp = temp_dir(out_dir.parent, prefix=f".{out_dir.name}.", suffix=".tmp")
    try:
        rec.write(str(tmp))
        replace_dir_atomic(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
