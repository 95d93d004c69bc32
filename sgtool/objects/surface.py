"""Gaussian centres moved onto the rendered surface.

A SLAM map's Gaussians sit a little *behind* the surface they render (about one radius in
the synthetic runs: the depth loss fits the composited depth, which the Gaussians' front
halves pull forward). Boxes from raw centres are therefore too deep for thin objects and
too big for walls-side ones. Here each Gaussian is moved along its viewing ray onto the
rendered (silhouette-normalised) depth of the frames that see it:

    for every view k (at most ``max_views``, spread over the run), a Gaussian i with camera
    depth z_i projecting to a pixel with rendered depth D and |z_i - D| <= ``max_shift_sigma``
    x r_i (it is on the visible surface, not occluded) gets the candidate position
    c_k + (D / z_i) (mu_i - c_k); the candidates of all views are averaged.

Each moved point stands for half a pixel footprint, ``pad = z / (2 f)`` (metres); Gaussians
no view sees keep their centre and ``pad = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgtool.objects.views import ViewStack, render_views
from sgtool.run_folder import Run


@dataclass
class SurfacePositions:
    """Per Gaussian: position on the surface [N, 3], half-footprint pad [N], moved mask [N]."""

    points: np.ndarray
    pad: np.ndarray
    moved: np.ndarray


def surface_positions(
    run: Run,
    *,
    max_views: int = 40,
    max_shift_sigma: float = 3.0,
    backend: str = "auto",
    device: str = "cpu",
    views: ViewStack | None = None,
) -> SurfacePositions:
    """Move every Gaussian of ``run`` onto the rendered surface (see the module docstring).

    ``views``: the renders to use (:func:`sgtool.objects.views.render_views`); without them
    up to ``max_views`` frames are rendered here."""
    if views is None:
        views = render_views(run, max_views=max_views, backend=backend, device=device, labels=False)
    cam = views.camera
    mu = run.map.means.detach().cpu().numpy().astype(np.float64)
    r = run.map.radii.detach().cpu().numpy().astype(np.float64)
    n = len(mu)
    acc = np.zeros((n, 3))
    foot = np.zeros(n)
    cnt = np.zeros(n)
    for c2w, depth in zip(views.c2w, views.depth, strict=True):
        w2c = np.linalg.inv(c2w)
        pc = mu @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        ok = z > 0.05
        zs = np.where(ok, z, 1.0)
        u = np.rint(cam.fx * pc[:, 0] / zs + cam.cx).astype(np.int64)
        v = np.rint(cam.fy * pc[:, 1] / zs + cam.cy).astype(np.int64)
        ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = np.nonzero(ok)[0]
        d = depth[v[idx], u[idx]].astype(np.float64)
        good = (d > 0) & (np.abs(z[idx] - d) <= max_shift_sigma * r[idx])
        idx, d = idx[good], d[good]
        origin = c2w[:3, 3]
        acc[idx] += origin + (d / z[idx])[:, None] * (mu[idx] - origin)
        foot[idx] += d / (2 * cam.fx)
        cnt[idx] += 1
    moved = cnt > 0
    pts = mu.copy()
    pad = np.zeros(n)
    pts[moved] = acc[moved] / cnt[moved, None]
    pad[moved] = foot[moved] / cnt[moved]
    return SurfacePositions(pts, pad, moved)
