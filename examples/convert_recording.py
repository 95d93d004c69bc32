"""Write a custom RGB-D recording (numpy arrays + intrinsics) in the generic folder format.

    python examples/convert_recording.py RECORDING.npz OUT_SEQ

RECORDING.npz holds ``rgb`` [N, H, W, 3] uint8, ``depth_m`` [N, H, W] float32 metres (0 =
invalid), ``K`` [3, 3] intrinsics and optionally ``c2w`` [N, 4, 4] poses and ``labels``
[N, H, W] class ids. Replace :func:`load_recording` with your sensor's reader. The output is
docs/formats/folder.md's layout, which `sgtool slam OUT_SEQ` reads.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

DEPTH_SCALE = 1000.0  # stored uint16 value per metre (millimetres)


def load_recording(path: Path) -> dict[str, np.ndarray]:
    """Your sensor's frames as arrays (here: an .npz with the keys of the module docstring)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def write_folder(rec: dict[str, np.ndarray], out: Path) -> None:
    rgb, depth, K = rec["rgb"], rec["depth_m"], rec["K"]  # noqa: N806
    n, h, w = depth.shape
    for sub in ("rgb", "depth") + (("labels",) if "labels" in rec else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(out / "rgb" / f"{i:06d}.png"), cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR))
        mm = np.clip(np.round(depth[i] * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{i:06d}.png"), mm)
        if "labels" in rec:
            cv2.imwrite(str(out / "labels" / f"{i:06d}.png"), rec["labels"][i].astype(np.uint16))
    camera = {
        "width": int(w), "height": int(h),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "depth_scale": DEPTH_SCALE,
    }  # fmt: skip
    (out / "camera.json").write_text(json.dumps(camera, indent=1))
    if "c2w" in rec:  # one camera-to-world per line, 16 numbers (row-major 4x4)
        lines = [" ".join(f"{v:.9g}" for v in p.reshape(-1)) for p in rec["c2w"]]
        (out / "poses.txt").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    write_folder(load_recording(args.recording), args.out)

    from sgtool import api

    seq = api.open_sequence(args.out)  # check: sgtool reads it back
    cam = seq.camera
    print(
        f"{args.out}: {len(seq)} frames, {cam.width}x{cam.height}, fx {cam.fx:g}, "
        f"format {seq.format_name}, poses {'yes' if seq.has_poses else 'no'}"
    )


if __name__ == "__main__":
    main()
