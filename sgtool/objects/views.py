"""The run's map rendered at some of its frames: what each view shows (depth and class).

One stack of renders serves both the surface step (:mod:`sgtool.objects.surface`, which moves
Gaussians onto the rendered depth) and the gap test (:mod:`sgtool.objects.gaps`, which asks
what the views showed between two pieces of an object).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgtool.geometry.camera import Camera
from sgtool.run_folder import Run

#: pixels with a rendered silhouette at or below this show nothing (depth 0, label -1)
SILHOUETTE_MIN = 0.5


@dataclass
class ViewStack:
    """Renders of a map at ``V`` camera poses.

    ``depth`` [V, H, W] float32 metres, the silhouette-normalised rendered depth (0 where the
    silhouette is <= ``SILHOUETTE_MIN``: nothing mapped there); ``labels`` [V, H, W] int64,
    the classifier's class of the rendered feature (-1 where nothing is rendered, or for
    every pixel of a run without semantics); ``c2w`` [V, 4, 4]; ``frames`` [V] the run's frame
    index of each view.
    """

    camera: Camera
    c2w: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    frames: np.ndarray

    def __len__(self) -> int:
        return len(self.c2w)


def render_views(
    run: Run,
    *,
    max_views: int = 40,
    backend: str = "auto",
    device: str = "cpu",
    labels: bool = True,
) -> ViewStack:
    """Render ``run``'s map at up to ``max_views`` of its frames (spread evenly, estimated
    poses, the run's camera); ``labels`` also renders the features and classifies them."""
    import torch

    from sgtool.floorplan.occupancy import view_indices
    from sgtool.render import Renderer

    cam = run.camera
    gmap = run.map.to(device)
    renderer = Renderer.resolve(backend, gmap.device)
    clf = run.classifier.to(device) if (labels and run.classifier is not None) else None
    frames = view_indices(len(run.c2w), max_views)
    depths, labs = [], []
    with torch.no_grad():
        for k in frames:
            w2c = torch.as_tensor(
                np.linalg.inv(run.c2w[k]), dtype=gmap.means.dtype, device=gmap.means.device
            )
            out = renderer.render_map(gmap, cam, w2c, features=clf is not None)
            sil = out.silhouette
            keep = sil > SILHOUETTE_MIN
            s = torch.where(keep, sil, torch.ones_like(sil))
            depths.append(torch.where(keep, out.depth / s, torch.zeros_like(sil)).float().cpu())
            if clf is not None:
                lab = clf((out.features / s[..., None]).float()).argmax(-1)
                labs.append(torch.where(keep, lab, torch.full_like(lab, -1)).cpu())
            else:
                labs.append(torch.full(sil.shape, -1, dtype=torch.int64))
    shape = (0, cam.height, cam.width)
    return ViewStack(
        camera=cam,
        c2w=np.asarray(run.c2w, dtype=np.float64)[frames].reshape(-1, 4, 4),
        depth=torch.stack(depths).numpy() if depths else np.zeros(shape, np.float32),
        labels=torch.stack(labs).numpy().astype(np.int64) if labs else np.zeros(shape, np.int64),
        frames=np.asarray(frames, dtype=np.int64),
    )
