"""Loss terms of tracking and mapping (DESIGN.md, "The method in one page").

All image tensors are HWC: rgb [H, W, 3], depth [H, W], features [H, W, F]; masks [H, W] bool.
Each masked loss is the mean over the masked pixels (0 when the mask is empty).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def l1_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean absolute error over masked pixels; pred/target [H, W] or [H, W, C]."""
    diff = (pred - target).abs()
    if diff.ndim == 3:
        diff = diff.mean(-1)
    if mask is None:
        return diff.mean()
    m = mask.to(diff.dtype)
    return (diff * m).sum() / m.sum().clamp_min(1.0)


def _gaussian_1d(size: int, sigma: float, dtype, device) -> Tensor:
    """[size] normalised Gaussian taps."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _gaussian_window(size: int, sigma: float, dtype, device) -> Tensor:
    """[size, size] normalised 2D Gaussian (the outer product of :func:`_gaussian_1d`)."""
    g = _gaussian_1d(size, sigma, dtype, device)
    return g[:, None] * g[None, :]


_BANDS: dict[tuple, Tensor] = {}


def _band(n: int, size: int, sigma: float, dtype, device) -> Tensor:
    """[n, n - size + 1] matrix whose column j holds the Gaussian taps at rows j .. j+size-1:
    ``z @ band`` is the 1D "valid" Gaussian filter of the rows of z (cached per shape)."""
    key = (n, size, sigma, dtype, str(device))
    m = _BANDS.get(key)
    if m is None:
        g = _gaussian_1d(size, sigma, dtype, device)
        m = torch.zeros(n, n - size + 1, dtype=dtype, device=device)
        for j in range(n - size + 1):
            m[j : j + size, j] = g
        if len(_BANDS) > 32:
            _BANDS.clear()
        _BANDS[key] = m
    return m


def ssim(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of two [H, W, 3] images in [0, 1] (Gaussian 11x11 window, sigma 1.5, valid
    windows only, C1 = 0.01^2, C2 = 0.03^2), differentiable.

    The separable window is applied as two banded matrix products (rows, then columns) over the
    five stacked moments x, y, x^2, y^2, xy: the same filter as a 2D 11x11 convolution up to
    float rounding (about 1e-7), and 2-3x faster than ``conv2d`` forward and backward on CPU."""
    h, w, c = pred.shape
    if h < window or w < window:
        raise ValueError(f"ssim: image {h}x{w} is smaller than the {window}x{window} window")
    x = pred.permute(2, 0, 1)
    y = target.permute(2, 0, 1)
    z = torch.cat([x, y, x * x, y * y, x * y])  # [5C, H, W]
    bw = _band(w, window, sigma, pred.dtype, pred.device)  # [W, W']
    bh = _band(h, window, sigma, pred.dtype, pred.device)  # [H, H']
    f = bh.T @ (z @ bw)  # [5C, H', W']
    mu_x, mu_y, exx, eyy, exy = f.split(c)
    sxx = exx - mu_x**2
    syy = eyy - mu_y**2
    sxy = exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def ssim_conv(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """:func:`ssim` with a grouped 2D ``conv2d`` (the textbook form; the test oracle)."""
    x = pred.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None]
    c = x.shape[1]
    w = _gaussian_window(window, sigma, x.dtype, x.device).expand(c, 1, window, window)

    def filt(z: Tensor) -> Tensor:
        return F.conv2d(z, w, groups=c)

    mu_x, mu_y = filt(x), filt(y)
    sxx = filt(x * x) - mu_x**2
    syy = filt(y * y) - mu_y**2
    sxy = filt(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def rgb_mapping_loss(pred: Tensor, target: Tensor, mask: Tensor | None, ssim_lambda: float = 0.2):
    """(1 - lambda) L1 + lambda (1 - SSIM); SSIM on the whole image (masked pixels of both
    images set to the target so that they do not count as structure)."""
    l1 = l1_loss(pred, target, mask)
    if ssim_lambda <= 0:
        return l1
    p = pred if mask is None else torch.where(mask[..., None], pred, target)
    return (1 - ssim_lambda) * l1 + ssim_lambda * (1 - ssim(p, target))


def cross_entropy_loss(logits: Tensor, labels: Tensor, ignore_index: int = -1) -> Tensor:
    """Pixel-wise CE of logits [H, W, C] against labels [H, W] (ignore_index skipped)."""
    flat = labels.reshape(-1)
    if not bool((flat != ignore_index).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), flat, ignore_index=ignore_index)


def semantic_loss(
    features: Tensor,
    target: Tensor,
    labels: Tensor,
    valid: Tensor,
    classifier: torch.nn.Module,
    feature_weight: float = 0.01,
    ce_weight: float = 0.01,
) -> tuple[Tensor, Tensor, Tensor]:
    """The semantic part of the mapping loss, ``(feature_weight * feature + ce_weight * ce,
    feature, ce)``: feature = L1 of features [H, W, F] against target [H, W, F] over labelled
    (labels >= 0) valid pixels, ce = CE of ``classifier(features)`` against labels [H, W]
    int64 over valid pixels (-1 = ignore); valid [H, W] bool."""
    feature = l1_loss(features, target, (labels >= 0) & valid)
    ce = cross_entropy_loss(classifier(features), torch.where(valid, labels, -1))
    return feature_weight * feature + ce_weight * ce, feature, ce


def feature_l1_loss(features: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """L1 between rendered features [H, W, F] and the feature target [H, W, F]."""
    return l1_loss(features, target, mask)


def tracking_loss(
    rgb: Tensor,
    depth: Tensor,
    target_rgb: Tensor,
    target_depth: Tensor,
    mask: Tensor,
    rgb_weight: float = 0.5,
    depth_weight: float = 1.0,
) -> Tensor:
    """rgb_weight L1(rgb) + depth_weight L1(depth) over ``mask`` (silhouette and valid depth)."""
    return rgb_weight * l1_loss(rgb, target_rgb, mask) + depth_weight * l1_loss(
        depth, target_depth, mask
    )
