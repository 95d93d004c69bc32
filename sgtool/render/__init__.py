"""Differentiable rendering of isotropic semantic Gaussians.

One entry point, :func:`render`, and :class:`Renderer`, a backend resolved once that renders
a whole :class:`~sgtool.map.gaussian_map.GaussianMap` (``render_map``). Backends ("reference"
pure torch, "native" C++/OpenMP, "gsplat" CUDA, "dense" brute force for tiny tests)
share the math contract written down in :mod:`sgtool.render.types` and never change results
beyond float tolerance.
"""

from __future__ import annotations

import logging
import typing

import torch
from torch import Tensor

from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.render.renderer import Renderer
from sgtool.render.types import RenderOutput

__all__ = [
    "BACKENDS",
    "RenderOutput",
    "Renderer",
    "available_backends",
    "render",
    "resolve_backend",
]

log = logging.getLogger(__name__)

from sgtool.config import BackendName  # noqa: E402 - the choices live with the config

BACKENDS: tuple[str, ...] = typing.get_args(BackendName)


def _native_available() -> bool:
    try:
        from sgtool.render import native
    except ImportError:
        return False
    return native.is_available()


def _gsplat_available() -> bool:
    try:
        from sgtool.render import gsplat_backend
    except ImportError:
        return False
    return gsplat_backend.is_available()


def available_backends() -> list[str]:
    """Backends usable in this environment (without forcing a native build)."""
    names = ["reference", "dense"]
    if _native_available():
        names.insert(0, "native")
    if _gsplat_available():
        names.insert(0, "gsplat")
    return names


def resolve_backend(backend: str, device: torch.device | str) -> str:
    """Map "auto" to gsplat on CUDA, else native, else reference; validate explicit names."""
    if backend not in BACKENDS:
        raise ConfigError(
            f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}"
        )
    if backend == "native" and not _native_available():
        raise ConfigError(
            "render backend 'native' is not available (build it with "
            "`python -m sgtool.render.native --build`); use backend 'reference' instead"
        )
    if backend == "gsplat" and not _gsplat_available():
        raise ConfigError(
            "render backend 'gsplat' is not available (it needs CUDA and `pip install gsplat`); "
            "use backend 'reference' instead"
        )
    if backend != "auto":
        return backend
    if torch.device(device).type == "cuda" and _gsplat_available():
        return "gsplat"
    if torch.device(device).type == "cpu" and _native_available():
        return "native"
    return "reference"


def render(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    rgb: Tensor,  # [N, 3]
    opacity: Tensor,  # [N] in [0, 1]
    features: Tensor | None,  # [N, F]
    camera: Camera,
    w2c: Tensor,  # [4, 4] world-to-camera
    *,
    backend: str = "auto",
    near: float = 0.01,
) -> RenderOutput:
    """Render colour, depth, silhouette and features of isotropic Gaussians.

    Args:
        means: [N, 3] centres in world coordinates, metres.
        radii: [N] standard deviations, metres (isotropic).
        rgb: [N, 3] colours (usually in [0, 1]).
        opacity: [N] opacities in [0, 1].
        features: [N, F] semantic embeddings, or None (then ``out.features`` is [H, W, 0]).
        camera: intrinsics; the image is camera.height x camera.width.
        w2c: [4, 4] world-to-camera pose; may be built from parameters that require grad.
        backend: "auto", "reference", "native", "gsplat" or "dense".
        near: Gaussians with camera depth below this (metres) are culled.

    Returns:
        RenderOutput with rgb [H, W, 3], depth [H, W], silhouette [H, W], features [H, W, F],
        radii_px [N] and visible [N]. Differentiable w.r.t. means, radii, rgb, opacity,
        features and w2c (not w.r.t. the discrete culling, sorting and thresholds).

    Raises:
        ValueError: wrong shapes, mixed dtypes or devices, non-float inputs (a caller bug).
        ConfigError: unknown backend, or "native"/"gsplat" asked for where unavailable.

    Example:
        >>> cam = Camera(32, 24, 30.0, 30.0, 15.5, 11.5)
        >>> out = render(torch.tensor([[0.0, 0, 2]]), torch.tensor([0.1]),
        ...              torch.tensor([[1.0, 0, 0]]), torch.tensor([0.9]), None, cam,
        ...              torch.eye(4), backend="reference")
        >>> out.rgb.shape
        torch.Size([24, 32, 3])
    """
    _check_inputs(means, radii, rgb, opacity, features, camera, w2c)
    if features is None:
        features = means.new_zeros((means.shape[0], 0))
    name = resolve_backend(backend, means.device)
    if name == "dense":
        from sgtool.render.dense import render_dense as fn
    elif name == "reference":
        from sgtool.render.reference import render_reference as fn
    elif name == "native":
        from sgtool.render.native import render_native as fn
    else:
        from sgtool.render.gsplat_backend import render_gsplat as fn
    return fn(means, radii, rgb, opacity, features, camera, w2c, near=near)


def _check_inputs(means, radii, rgb, opacity, features, camera, w2c) -> None:
    """Shapes, dtypes and devices, checked once at the entry point (ValueError: a caller bug)."""
    tensors = [means, radii, rgb, opacity, w2c] + ([features] if features is not None else [])
    if not all(isinstance(t, Tensor) for t in tensors):
        raise ValueError("render: means, radii, rgb, opacity, features and w2c must be tensors")
    if not isinstance(camera, Camera):
        raise ValueError(f"render: camera must be a sgtool Camera, got {type(camera).__name__}")
    n = means.shape[0] if means.ndim == 2 else -1
    problems = []
    if means.ndim != 2 or means.shape[1] != 3:
        problems.append(f"means must be [N, 3], got {list(means.shape)}")
    if radii.shape != (n,):
        problems.append(f"radii must be [{n}], got {list(radii.shape)}")
    if rgb.shape != (n, 3):
        problems.append(f"rgb must be [{n}, 3], got {list(rgb.shape)}")
    if opacity.shape != (n,):
        problems.append(f"opacity must be [{n}], got {list(opacity.shape)}")
    if features is not None and (features.ndim != 2 or features.shape[0] != n):
        problems.append(f"features must be [{n}, F], got {list(features.shape)}")
    if w2c.shape != (4, 4):
        problems.append(f"w2c must be [4, 4], got {list(w2c.shape)}")
    devices = sorted({str(t.device) for t in tensors})
    if len(devices) > 1:
        problems.append(f"all inputs must be on one device, got {devices}")
    dtypes = sorted({str(t.dtype) for t in tensors})
    if len(dtypes) > 1:
        problems.append(f"all inputs must share one dtype, got {dtypes}")
    elif not means.is_floating_point():
        problems.append(f"inputs must be floating point, got {dtypes[0]}")
    if problems:
        raise ValueError("render: " + "; ".join(problems))
