"""Write the same frames in every recording format sgtool reads, for `sgtool bench read`.

    python scripts/bench_read_data.py OUT [--frames 20]

OUT/folder (`sgtool synth` 320x240, converted), OUT/scene.sens, OUT/nerfstudio and
OUT/redwood from those frames; OUT/scene_2x.sens (colour at 640x480, so the depth is
registered to it); OUT/k4a.mkv (MJPEG 1280x720 colour, 640x576 depth: the Azure Kinect's
usual mode, so its frames differ) and OUT/k4a_folder (that recording converted, 1280x720).
Uses the tests' writers (tests/data/recordings.py), run from the repository root.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=20)
    a = ap.parse_args()
    from sgtool.data import open_sequence
    from sgtool.data.convert import convert_sequence
    from sgtool.geometry.camera import Camera
    from sgtool.synth import SynthConfig, write_scene
    from tests.data.recordings import (
        textured,
        write_k4a_mkv,
        write_nerfstudio,
        write_redwood,
        write_sens,
    )
    from tests.data.test_registration import _extrinsic, _raycast

    out = a.out
    out.mkdir(parents=True)
    write_scene(out / "synth", SynthConfig(frames=a.frames, width=320, height=240, seed=0))
    convert_sequence(open_sequence(out / "synth", downscale=1.0), out / "folder")
    seq = open_sequence(out / "folder", downscale=1.0)
    frames = [
        (
            np.round(f.rgb * 255).astype(np.uint8),
            np.round(f.depth_m * 1000).astype(np.uint16),
            f.c2w,
        )
        for f in seq
    ]
    K = seq.camera.K
    write_sens(out / "scene.sens", frames, K, K, color_compression=2)
    # ScanNet-like: colour at twice the depth's size, so the depth is registered
    big = [
        (cv2.resize(r, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC), d, p) for r, d, p in frames
    ]
    K2 = seq.camera.resized(2 * seq.camera.width, 2 * seq.camera.height).K
    write_sens(out / "scene_2x.sens", big, K2, K, color_compression=2)
    c = seq.camera
    cam = {"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height}
    write_nerfstudio(out / "nerfstudio", frames, cam)
    write_redwood(out / "redwood", frames, K)
    depth_cam = Camera(640, 576, 504.6, 504.7, 332.8, 348.8,
                       (0.548, -0.021, 2e-5, -7e-5, -0.0027, 0.89, 0.086, -0.014))  # fmt: skip
    color_cam = Camera(1280, 720, 611.8, 611.9, 639.3, 365.9,
                       (0.33, -2.49, -1.6e-4, -1.3e-4, 1.45, 0.21, -2.30, 1.38))  # fmt: skip
    depth_m, _ = _raycast(depth_cam, np.eye(4))
    mm = np.round(depth_m * 1000).astype(np.uint16)
    colors = [textured(720, 1280, seed=k) for k in range(a.frames)]
    write_k4a_mkv(out / "k4a.mkv", colors, [mm] * a.frames, depth_cam, color_cam, _extrinsic(),
                  fps=30)  # fmt: skip
    convert_sequence(open_sequence(out / "k4a.mkv", downscale=1.0), out / "k4a_folder")


if __name__ == "__main__":
    main()
