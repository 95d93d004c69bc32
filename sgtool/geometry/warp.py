"""Reprojection warp: resample a destination image at where each source pixel lands.

For every source pixel p = (u, v) with depth d (metres, camera z), the 3D point
``X = d * K^-1 [u, v, 1]`` is moved into the destination camera by ``w2c_dst @ c2w_src``
and projected with ``K``; the destination image is sampled there bilinearly. The result is
aligned with the *source* pixel grid: ``warped[v, u]`` is what the destination sees at the
point source pixel (u, v) observes, so it can be compared directly with the source image.

Pixel convention (see :mod:`sgtool.geometry`): pixel (u, v) has its centre at (u, v). With
``torch.nn.functional.grid_sample(..., align_corners=False)`` a pixel centre u maps to the
normalised coordinate ``x = (2 u + 1) / W - 1`` (and likewise for v with H); :func:`pixel_to_grid`
does that, and the tests check that sampling at integer centres returns the pixels exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

__all__ = ["WarpResult", "backproject", "pixel_grid", "pixel_to_grid", "warp_to"]

#: pixels projecting this far (pixels) outside the outermost centres still count as in view
_EDGE_TOL_PX = 1e-3


@dataclass
class WarpResult:
    """What :func:`warp_to` returns, aligned with the source pixel grid (H x W).

    Attributes:
        warped: [H, W, C] the destination image sampled where each source pixel projects
            (0 where not valid).
        valid: [H, W] bool: source depth valid, in front of the destination camera, inside
            the destination image and (when a destination depth was given) not occluded.
        projected_depth: [H, W] metres, the destination-camera z of each source pixel's point.
        uv: [H, W, 2] the projected position (u, v) in destination pixels.
        sampled_depth: [H, W] the destination depth sampled at ``uv`` (zeros when no
            destination depth was given).
    """

    warped: Tensor
    valid: Tensor
    projected_depth: Tensor
    uv: Tensor
    sampled_depth: Tensor


def pixel_grid(height: int, width: int, *, dtype=torch.float32, device=None) -> Tensor:
    """[H, W, 2] pixel centres (u, v): column u in [0, W), row v in [0, H)."""
    vs, us = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([us, vs], dim=-1)


def pixel_to_grid(uv: Tensor, height: int, width: int) -> Tensor:
    """Pixel coordinates [..., 2] (u, v) to grid_sample coordinates for align_corners=False."""
    x = (2.0 * uv[..., 0] + 1.0) / width - 1.0
    y = (2.0 * uv[..., 1] + 1.0) / height - 1.0
    return torch.stack([x, y], dim=-1)


def backproject(depth: Tensor, K: Tensor) -> Tensor:  # noqa: N803
    """Camera-frame points [H, W, 3] (metres) of every pixel of ``depth`` [H, W] (camera z)."""
    H, W = depth.shape  # noqa: N806
    uv = pixel_grid(H, W, dtype=depth.dtype, device=depth.device)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x * depth, y * depth, depth], dim=-1)


def _sample(image: Tensor, grid: Tensor) -> Tensor:
    """Bilinear sample ``image`` [H, W, C] at ``grid`` [H', W', 2] (normalised) -> [H', W', C]."""
    out = F.grid_sample(
        image.permute(2, 0, 1)[None],
        grid[None],
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return out[0].permute(1, 2, 0)


def warp_to(
    src_depth: Tensor,  # [H, W] metres
    target_image: Tensor,  # [Ht, Wt, C]
    K: Tensor,  # [3, 3]  # noqa: N803
    c2w_src: Tensor,  # [4, 4]
    w2c_dst: Tensor,  # [4, 4]
    *,
    target_depth: Tensor | None = None,  # [Ht, Wt] metres
    occlusion_threshold: float = 0.05,
    near: float = 0.01,
    src_valid: Tensor | None = None,  # [H, W] bool
) -> WarpResult:
    """Warp ``target_image`` (seen by the destination camera) onto the source pixel grid.

    Args:
        src_depth: [H, W] source depth in metres (camera z); <= 0 means invalid.
        target_image: [Ht, Wt, C] destination image (any channels: colour, features, depth).
        K: [3, 3] pinhole intrinsics (no skew) shared by both cameras; pixel centres at
            integer coordinates.
        c2w_src: [4, 4] source camera-to-world pose.
        w2c_dst: [4, 4] destination world-to-camera pose.
        target_depth: [Ht, Wt] destination depth in metres; when given, a source pixel whose
            projected depth differs from the (bilinearly sampled) destination depth by more
            than ``occlusion_threshold`` metres, or lands where the destination depth is
            invalid (<= 0), is masked as occluded.
        occlusion_threshold: metres, see ``target_depth``.
        near: points with destination z below this (metres) are invalid.
        src_valid: optional [H, W] bool mask of usable source pixels (ANDed into ``valid``).

    Returns:
        :class:`WarpResult` (warped [H, W, C], valid [H, W], projected_depth [H, W], uv, ...).
        A pixel is "in view" when all four bilinear taps lie inside the destination image,
        i.e. ``0 <= u' <= Wt - 1`` and ``0 <= v' <= Ht - 1`` (to within 1e-3 px; the sampler
        clamps to the border there).

    Differentiable w.r.t. ``src_depth``, ``target_image``, ``target_depth``, ``K`` and both
    poses (the validity mask itself is piecewise constant and carries no gradient).

    Example:
        >>> K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
        >>> img = torch.rand(12, 16, 3)
        >>> out = warp_to(torch.full((12, 16), 2.0), img, K, torch.eye(4), torch.eye(4))
        >>> bool(torch.allclose(out.warped, img, atol=1e-5)), bool(out.valid.all())
        (True, True)
    """
    _check(src_depth, target_image, K, c2w_src, w2c_dst, target_depth, src_valid)
    Ht, Wt = target_image.shape[:2]  # noqa: N806
    pts = backproject(src_depth, K)  # [H, W, 3] source camera
    T = w2c_dst @ c2w_src  # noqa: N806  source camera -> destination camera
    p = pts @ T[:3, :3].T + T[:3, 3]
    z = p[..., 2]
    in_front = z >= near
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u = K[0, 0] * p[..., 0] / z_safe + K[0, 2]
    v = K[1, 1] * p[..., 1] / z_safe + K[1, 2]
    uv = torch.stack([u, v], dim=-1)
    with torch.no_grad():
        tol = _EDGE_TOL_PX  # round-off at the border (identity warp) must not drop pixels
        in_view = (u >= -tol) & (u <= Wt - 1 + tol) & (v >= -tol) & (v <= Ht - 1 + tol)
        valid = (src_depth > 0) & in_front & in_view
        if src_valid is not None:
            valid = valid & src_valid.bool()
    grid = pixel_to_grid(uv, Ht, Wt)
    # keep invalid (possibly huge) coordinates out of the sampler
    grid = torch.where(valid[..., None], grid, torch.zeros_like(grid))
    warped = _sample(target_image, grid)
    if target_depth is not None:
        sampled_depth = _sample(target_depth[..., None], grid)[..., 0]
        with torch.no_grad():
            # a tap on invalid (0) destination depth drags the sample towards 0 -> also rejected
            consistent = (z - sampled_depth).abs() <= occlusion_threshold
            valid = valid & (sampled_depth > 0) & consistent
    else:
        sampled_depth = torch.zeros_like(z)
    warped = torch.where(valid[..., None], warped, torch.zeros_like(warped))
    return WarpResult(
        warped=warped, valid=valid, projected_depth=z, uv=uv, sampled_depth=sampled_depth
    )


def _check(src_depth, target_image, K, c2w_src, w2c_dst, target_depth, src_valid) -> None:  # noqa: N803
    problems = []
    if src_depth.ndim != 2:
        problems.append(f"src_depth must be [H, W], got {list(src_depth.shape)}")
    if target_image.ndim != 3:
        problems.append(f"target_image must be [H, W, C], got {list(target_image.shape)}")
    if K.shape != (3, 3):
        problems.append(f"K must be [3, 3], got {list(K.shape)}")
    for name, m in (("c2w_src", c2w_src), ("w2c_dst", w2c_dst)):
        if m.shape != (4, 4):
            problems.append(f"{name} must be [4, 4], got {list(m.shape)}")
    if target_depth is not None and target_depth.shape != target_image.shape[:2]:
        problems.append(
            f"target_depth must be {list(target_image.shape[:2])}, got {list(target_depth.shape)}"
        )
    if src_valid is not None and src_valid.shape != src_depth.shape:
        problems.append(f"src_valid must be {list(src_depth.shape)}, got {list(src_valid.shape)}")
    if problems:
        raise ValueError("warp_to: " + "; ".join(problems))
