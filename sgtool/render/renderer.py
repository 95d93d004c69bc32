"""A render backend resolved once: :class:`Renderer` (backend name, near plane, device).

SLAM, bundle adjustment, metrics, eval views and mesh export hold one ``Renderer`` instead of
passing a backend string and a ``near`` float side by side and unpacking
``GaussianMap.render_inputs()`` at every call site. :meth:`Renderer.render_map` calls the
functional entry point :func:`sgtool.render.render` (which stays the one place backends are
dispatched), so results are exactly those of ``render(*gmap.render_inputs(), ...)``.

Example:
    >>> r = Renderer.resolve("reference", device="cpu")
    >>> out = r.render_map(gmap, camera, torch.eye(4))  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.render.types import RenderOutput

if TYPE_CHECKING:
    from sgtool.config import RenderConfig
    from sgtool.map.gaussian_map import GaussianMap

DEFAULT_NEAR_M = 0.01


@dataclass(frozen=True)
class Renderer:
    """How maps are rendered: a concrete backend, the near plane and the device.

    Attributes:
        backend: a resolved backend name ("reference", "native", "gsplat" or "dense"; never
            "auto": use :meth:`resolve`).
        near: Gaussians closer to the camera than this (metres) are culled.
        device: where the map and poses live.
    """

    backend: str
    near: float = DEFAULT_NEAR_M
    device: torch.device = torch.device("cpu")

    @classmethod
    def resolve(
        cls,
        backend: str = "auto",
        device: torch.device | str = "cpu",
        near: float = DEFAULT_NEAR_M,
    ) -> Renderer:
        """Resolve ``backend`` ("auto" -> gsplat on CUDA, else native, else reference) once.

        Raises:
            ConfigError: unknown backend, or "native"/"gsplat" asked for where unavailable.
        """
        from sgtool.render import resolve_backend

        device = torch.device(device)
        return cls(resolve_backend(backend, device), float(near), device)

    @classmethod
    def from_config(cls, render: RenderConfig, device: torch.device | str) -> Renderer:
        """The renderer of a ``[render]`` config section (``backend``, ``near``) on ``device``."""
        return cls.resolve(render.backend, device, render.near)

    def render(
        self,
        means: Tensor,  # [N, 3] world, metres
        radii: Tensor,  # [N] metres
        rgb: Tensor,  # [N, 3]
        opacity: Tensor,  # [N] in [0, 1]
        features: Tensor | None,  # [N, F]
        camera: Camera,
        w2c: Tensor,  # [4, 4] world-to-camera
    ) -> RenderOutput:
        """:func:`sgtool.render.render` with this backend and near plane."""
        from sgtool.render import render

        return render(
            means, radii, rgb, opacity, features, camera, w2c, backend=self.backend, near=self.near
        )

    def render_map(
        self,
        gmap: GaussianMap,
        camera: Camera,
        w2c: Tensor,  # [4, 4] world-to-camera
        *,
        features: bool = True,
    ) -> RenderOutput:
        """Render ``gmap`` at ``w2c``; ``features=False`` skips the embeddings (then
        ``out.features`` is [H, W, 0]). Differentiable like :func:`sgtool.render.render`."""
        means, radii, rgb, opacity, emb = gmap.render_inputs()
        return self.render(means, radii, rgb, opacity, emb if features else None, camera, w2c)
