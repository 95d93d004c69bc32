"""Open a run folder and render its map at the pose of one processed frame.

    python examples/render_view.py RUN OUT.png [--frame I] [--backend auto]

Writes the colour render beside a false-colour depth image (left: rgb, right: depth) and
prints the view's mean depth and silhouette coverage.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from sgtool import api


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("out")
    ap.add_argument("--frame", type=int, default=0, help="processed frame whose pose to use")
    ap.add_argument("--backend", default="auto", help="auto, native, reference, gsplat")
    args = ap.parse_args()

    run = api.open_run(args.run)
    c2w = run.c2w[args.frame]  # [4, 4] estimated camera-to-world (the map's world frame)
    view = api.render_view(run, c2w, backend=args.backend)
    valid = view.depth > 0
    depth_8 = np.zeros(view.depth.shape, np.uint8)
    if valid.any():
        d = view.depth / view.depth[valid].max()
        depth_8 = (255 * np.clip(d, 0, 1)).astype(np.uint8)
    depth_rgb = cv2.applyColorMap(depth_8, cv2.COLORMAP_VIRIDIS)
    rgb_bgr = cv2.cvtColor((255 * view.rgb).round().astype(np.uint8), cv2.COLOR_RGB2BGR)
    cv2.imwrite(args.out, np.concatenate([rgb_bgr, depth_rgb], axis=1))
    print(
        f"{run.camera.width}x{run.camera.height} view of frame {args.frame}: mean depth "
        f"{view.depth[valid].mean() if valid.any() else 0:.3f} m, silhouette > 0.5 on "
        f"{100 * (view.silhouette > 0.5).mean():.1f}% of pixels -> {args.out}"
    )


if __name__ == "__main__":
    main()
