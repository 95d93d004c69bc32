"""Image metrics: PSNR, SSIM, MS-SSIM, depth L1 and (with local weights) LPIPS.

Inputs are H x W x 3 colour images in [0, 1] (numpy or torch, any float dtype) and H x W depth
maps in metres. Scalar metrics are computed in float64 on the CPU and returned as Python floats;
:func:`ssim_map` is the differentiable torch version the SLAM losses reuse.

SSIM follows Wang et al. 2004 and its reference MATLAB code: Gaussian window 11 x 11,
sigma 1.5, K1 = 0.01, K2 = 0.03, statistics over the *valid* region (no padding), mean over
pixels and channels -- the value ``skimage.metrics.structural_similarity(...,
gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1)`` returns.
MS-SSIM follows Wang et al. 2003 as implemented by ``pytorch_msssim.ms_ssim`` (which the
SplaTAM / SemGauss-SLAM evaluation calls and reports as "SSIM"): 5 scales with weights
(0.0448, 0.2856, 0.3001, 0.2363, 0.1333), 2x2 average pooling (odd sizes padded by one),
contrast terms clamped at 0, product per channel then mean over channels.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

log = logging.getLogger(__name__)

#: MS-SSIM scale weights (Wang, Simoncelli and Bovik 2003)
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
_WARNED_SIZES: set[tuple[int, int]] = set()  # image sizes already warned about (MS-SSIM scales)


def _to_tensor(x, name: str, dtype: torch.dtype = torch.float64) -> Tensor:
    """numpy / torch image -> detached CPU tensor of ``dtype`` (shape kept)."""
    if isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    elif isinstance(x, Tensor):
        t = x.detach().cpu()
    else:
        raise TypeError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")
    return t.to(dtype)


def _check_pair(pred: Tensor, gt: Tensor, ndim: tuple[int, ...] = (2, 3)) -> None:
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred {list(pred.shape)} and gt {list(gt.shape)} must have the same shape"
        )
    if pred.ndim not in ndim:
        raise ValueError(f"expected an [H, W] or [H, W, C] image, got shape {list(pred.shape)}")


def _mask_tensor(mask, shape: tuple[int, int]) -> Tensor | None:
    if mask is None:
        return None
    m = _to_tensor(mask, "mask", torch.float64) > 0.5
    if tuple(m.shape) != tuple(shape):
        raise ValueError(f"mask must be {list(shape)}, got {list(m.shape)}")
    return m


def psnr(pred, gt, mask=None, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB, ``10 log10(range^2 / MSE)``.

    Args:
        pred, gt: [H, W, C] (or [H, W]) images, same shape.
        mask: optional [H, W] bool; the MSE is taken over these pixels (all channels).
        data_range: the value range (1.0 for images in [0, 1]).

    Returns:
        PSNR in dB; ``inf`` when the images are equal on the pixels used.
    """
    p, g = _to_tensor(pred, "pred"), _to_tensor(gt, "gt")
    _check_pair(p, g)
    err = (p - g) ** 2
    m = _mask_tensor(mask, tuple(p.shape[:2]))
    if m is not None:
        if not bool(m.any()):
            raise ValueError("psnr: the mask selects no pixels")
        err = err[m]
    mse = float(err.mean())
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(data_range**2 / mse)


def gaussian_window(
    size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA, dtype=torch.float64
) -> Tensor:
    """[size] normalised 1-D Gaussian, centred on the middle tap."""
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _blur(x: Tensor, win: Tensor, padding: int) -> Tensor:
    """Separable Gaussian blur of x [B, C, H, W] (zero padding ``padding``)."""
    c = x.shape[1]
    k = win.to(x.dtype).to(x.device)
    kh = k.view(1, 1, -1, 1).expand(c, 1, -1, 1)
    kw = k.view(1, 1, 1, -1).expand(c, 1, 1, -1)
    x = F.conv2d(x, kh, padding=(padding, 0), groups=c)
    return F.conv2d(x, kw, padding=(0, padding), groups=c)


def _ssim_cs_bchw(
    x: Tensor, y: Tensor, data_range: float, win: Tensor, padding: int
) -> tuple[Tensor, Tensor]:
    """SSIM map and contrast-structure map, both [B, C, H', W']."""
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    mu_x = _blur(x, win, padding)
    mu_y = _blur(y, win, padding)
    sxx = _blur(x * x, win, padding) - mu_x**2
    syy = _blur(y * y, win, padding) - mu_y**2
    sxy = _blur(x * y, win, padding) - mu_x * mu_y
    cs = (2 * sxy + c2) / (sxx + syy + c2)
    lum = (2 * mu_x * mu_y + c1) / (mu_x**2 + mu_y**2 + c1)
    return lum * cs, cs


def _hwc_to_bchw(t: Tensor) -> Tensor:
    if t.ndim == 2:
        t = t[..., None]
    return t.permute(2, 0, 1)[None]


def ssim_map(
    pred: Tensor,  # [H, W, C]
    gt: Tensor,  # [H, W, C]
    *,
    data_range: float = 1.0,
    padding: str = "valid",
    window: int = SSIM_WINDOW,
    sigma: float = SSIM_SIGMA,
) -> Tensor:
    """Differentiable per-pixel SSIM (torch, same dtype and device as ``pred``).

    Args:
        pred, gt: [H, W, C] (or [H, W]) tensors; gradients flow into both.
        data_range: value range of the images.
        padding: "valid" (the standard: [H-10, W-10, C] map, no border effects) or "same"
            (zero padding, [H, W, C], as the 3DGS / SplaTAM loss ``1 - SSIM`` uses).
        window, sigma: Gaussian window size (odd) and standard deviation.

    Returns:
        [H', W', C] SSIM map; ``ssim_map(...).mean()`` is the image SSIM for "valid".

    Example:
        >>> loss = 1.0 - ssim_map(render.rgb, gt_rgb, padding="same").mean()
    """
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred {list(pred.shape)} and gt {list(gt.shape)} must have the same shape"
        )
    if window % 2 != 1:
        raise ValueError(f"window must be odd, got {window}")
    if padding not in ("valid", "same"):
        raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
    squeeze = pred.ndim == 2
    h, w = pred.shape[:2]
    if padding == "valid" and min(h, w) < window:
        raise ValueError(f"SSIM needs images of at least {window} x {window} pixels, got {h} x {w}")
    gt = gt.to(pred.dtype)
    win = gaussian_window(window, sigma, dtype=pred.dtype).to(pred.device)
    pad = 0 if padding == "valid" else window // 2
    s, _ = _ssim_cs_bchw(_hwc_to_bchw(pred), _hwc_to_bchw(gt), data_range, win, pad)
    out = s[0].permute(1, 2, 0)
    return out[..., 0] if squeeze else out


def ssim(pred, gt, mask=None, data_range: float = 1.0) -> float:
    """Structural similarity (Wang et al. 2004), window 11, sigma 1.5, valid region.

    Args:
        pred, gt: [H, W, C] (or [H, W]) images, at least 11 x 11.
        mask: optional [H, W] bool; the SSIM map is averaged over the mask pixels that lie in
            the valid region (5 pixels from each border).
        data_range: value range.

    Returns:
        mean SSIM over pixels (and channels), in [-1, 1].
    """
    p, g = _to_tensor(pred, "pred"), _to_tensor(gt, "gt")
    _check_pair(p, g)
    m = ssim_map(p, g, data_range=data_range)
    if m.ndim == 2:
        m = m[..., None]
    mk = _mask_tensor(mask, tuple(p.shape[:2]))
    if mk is not None:
        r = SSIM_WINDOW // 2
        mk = mk[r:-r, r:-r]
        if not bool(mk.any()):
            raise ValueError("ssim: the mask selects no pixels inside the valid region")
        return float(m[mk].mean())
    return float(m.mean())


def ms_ssim_levels(height: int, width: int, window: int = SSIM_WINDOW) -> int:
    """How many MS-SSIM scales an image of this size supports (5 when min side > 160).

    Scale L (1-based) needs ``min(H, W) > (window - 1) * 2 ** (L - 1)``, pytorch_msssim's
    condition; images with a smaller side than ``window`` support none.
    """
    side = min(height, width)
    levels = 0
    for level in range(1, len(MS_SSIM_WEIGHTS) + 1):
        if side > (window - 1) * 2 ** (level - 1):
            levels = level
    if levels == 0 and side >= window:
        levels = 1
    return levels


def ms_ssim(pred, gt, data_range: float = 1.0) -> float:
    """Multi-scale SSIM with the standard 5 scales (pytorch_msssim's definition).

    Images need ``min(H, W) > 160`` for all 5 scales. Smaller images use the largest number
    of scales L that fits (see :func:`ms_ssim_levels`) with the first L weights renormalised
    to sum to 1 (L = 1 is plain SSIM) and a warning is logged; below 11 pixels it raises.

    Args:
        pred, gt: [H, W, C] (or [H, W]) images.
        data_range: value range.

    Returns:
        MS-SSIM in [0, 1].
    """
    p, g = _to_tensor(pred, "pred"), _to_tensor(gt, "gt")
    _check_pair(p, g)
    h, w = p.shape[:2]
    levels = ms_ssim_levels(h, w)
    if levels == 0:
        raise ValueError(
            f"MS-SSIM needs images of at least {SSIM_WINDOW} x {SSIM_WINDOW}, got {h} x {w}"
        )
    weights = torch.tensor(MS_SSIM_WEIGHTS[:levels], dtype=torch.float64)
    if levels < len(MS_SSIM_WEIGHTS):
        if (h, w) not in _WARNED_SIZES:
            _WARNED_SIZES.add((h, w))
            # debug, not a warning: the eval table / report say it once (eval.ms_ssim_scales)
            log.debug(
                "MS-SSIM on a %d x %d image uses %d of 5 scales (needs min side > 160 for all)",
                h,
                w,
                levels,
            )
        weights = weights / weights.sum()
    x, y = _hwc_to_bchw(p), _hwc_to_bchw(g)
    win = gaussian_window(SSIM_WINDOW, SSIM_SIGMA)
    terms = []
    for level in range(levels):
        s, cs = _ssim_cs_bchw(x, y, data_range, win, 0)
        if level < levels - 1:
            terms.append(torch.relu(cs.flatten(2).mean(-1)))  # [1, C]
            pad = [d % 2 for d in x.shape[2:]]
            x = F.avg_pool2d(x, kernel_size=2, padding=pad)
            y = F.avg_pool2d(y, kernel_size=2, padding=pad)
    terms.append(torch.relu(s.flatten(2).mean(-1)))
    stack = torch.stack(terms)  # [L, 1, C]
    val = torch.prod(stack ** weights.view(-1, 1, 1), dim=0)  # [1, C]
    return float(val.mean())


def depth_l1_cm(pred_depth, gt_depth, mask=None) -> float:
    """Mean absolute depth error in centimetres over pixels with ground truth (gt > 0).

    Args:
        pred_depth: [H, W] rendered depth, metres.
        gt_depth: [H, W] ground-truth depth, metres, 0 = invalid.
        mask: optional [H, W] bool, further restricting the pixels.

    Returns:
        mean |pred - gt| * 100 over the selected pixels (NaN when none are valid).
    """
    p, g = _to_tensor(pred_depth, "pred_depth"), _to_tensor(gt_depth, "gt_depth")
    _check_pair(p, g, ndim=(2,))
    valid = g > 0
    m = _mask_tensor(mask, tuple(g.shape))
    if m is not None:
        valid &= m
    if not bool(valid.any()):
        return math.nan
    return float((p[valid] - g[valid]).abs().mean() * 100.0)


# --------------------------------------------------------------------------------------------
# LPIPS (AlexNet), from a local state dict only. Nothing is ever downloaded.
# --------------------------------------------------------------------------------------------

#: (key prefix in the lpips package's LPIPS(net="alex").state_dict(), out channels, kernel,
#: stride, padding, max-pool before this conv)
_ALEX_LAYERS = (
    ("net.slice1.0", 64, 11, 4, 2, False),
    ("net.slice2.3", 192, 5, 1, 2, True),
    ("net.slice3.6", 384, 3, 1, 1, True),
    ("net.slice4.8", 256, 3, 1, 1, False),
    ("net.slice5.10", 256, 3, 1, 1, False),
)
_LPIPS_SHIFT = (-0.030, -0.088, -0.188)
_LPIPS_SCALE = (0.458, 0.448, 0.450)


class LpipsAlex(torch.nn.Module):
    """AlexNet LPIPS (Zhang et al. 2018, v0.1) built from a state dict.

    The state dict uses the key names of ``lpips.LPIPS(net="alex").state_dict()``:
    ``net.slice1.0.weight/bias`` ... ``net.slice5.10.weight/bias`` (AlexNet convs) and
    ``lin0.model.1.weight`` ... ``lin4.model.1.weight`` ([1, C, 1, 1] linear heads);
    ``scaling_layer.shift/scale`` are optional (the standard values are used otherwise).
    """

    def __init__(self, state: dict[str, Tensor]):
        super().__init__()
        missing = [
            f"{p}.{s}"
            for p, *_ in _ALEX_LAYERS
            for s in ("weight", "bias")
            if f"{p}.{s}" not in state
        ]
        missing += [
            f"lin{i}.model.1.weight" for i in range(5) if f"lin{i}.model.1.weight" not in state
        ]
        if missing:
            raise KeyError(
                f"LPIPS state dict lacks {missing[:3]}{' ...' if len(missing) > 3 else ''}"
            )
        self.convs = torch.nn.ModuleList()
        in_ch = 3
        for prefix, out_ch, k, stride, pad, _ in _ALEX_LAYERS:
            conv = torch.nn.Conv2d(in_ch, out_ch, k, stride=stride, padding=pad)
            conv.weight.data.copy_(state[f"{prefix}.weight"])
            conv.bias.data.copy_(state[f"{prefix}.bias"])
            self.convs.append(conv)
            in_ch = out_ch
        self.lins = torch.nn.ParameterList(
            [torch.nn.Parameter(state[f"lin{i}.model.1.weight"].clone()) for i in range(5)]
        )
        shift = state.get("scaling_layer.shift", torch.tensor(_LPIPS_SHIFT).view(1, 3, 1, 1))
        scale = state.get("scaling_layer.scale", torch.tensor(_LPIPS_SCALE).view(1, 3, 1, 1))
        self.register_buffer("shift", shift.reshape(1, 3, 1, 1).float())
        self.register_buffer("scale", scale.reshape(1, 3, 1, 1).float())

    def features(self, x: Tensor) -> list[Tensor]:
        """x [B, 3, H, W] in [-1, 1] -> the 5 ReLU feature maps."""
        x = (x - self.shift) / self.scale
        feats = []
        for conv, (*_, pool) in zip(self.convs, _ALEX_LAYERS, strict=True):
            if pool:
                x = F.max_pool2d(x, kernel_size=3, stride=2)
            x = F.relu(conv(x))
            feats.append(x)
        return feats

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """x, y [B, 3, H, W] in [-1, 1] -> [B] LPIPS distances."""
        total = x.new_zeros(x.shape[0])
        for fx, fy, lin in zip(self.features(x), self.features(y), self.lins, strict=True):
            nx = fx / (torch.sqrt((fx**2).sum(1, keepdim=True)) + 1e-10)
            ny = fy / (torch.sqrt((fy**2).sum(1, keepdim=True)) + 1e-10)
            d = F.conv2d((nx - ny) ** 2, lin.to(x.dtype))  # [B, 1, h, w]
            total = total + d.mean(dim=(1, 2, 3))
        return total


def load_lpips(path: str | Path) -> LpipsAlex:
    """Load AlexNet LPIPS weights from a local ``.pth`` state dict (see :class:`LpipsAlex`)."""
    from sgtool.errors import ConfigError

    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"{path}: LPIPS weights file not found; pass a local AlexNet-LPIPS state dict"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        model = LpipsAlex(state)
    except (KeyError, RuntimeError, ValueError, OSError) as exc:
        raise ConfigError(
            f"{path}: not an AlexNet-LPIPS state dict ({exc}); "
            "save lpips.LPIPS(net='alex').state_dict() to a .pth file"
        ) from exc
    return model.eval()


def lpips(pred, gt, model: LpipsAlex) -> float:
    """LPIPS distance between two [H, W, 3] images in [0, 1] (mapped to [-1, 1], clamped).

    Follows the lpips package's AlexNet model (v0.1), which ``torchmetrics``'
    ``LearnedPerceptualImagePatchSimilarity(net_type="alex", normalize=True)`` wraps (as the
    SplaTAM evaluation calls it); checked here on random weights only.
    """
    p, g = _to_tensor(pred, "pred", torch.float32), _to_tensor(gt, "gt", torch.float32)
    _check_pair(p, g, ndim=(3,))
    x = _hwc_to_bchw(p.clamp(0, 1)) * 2 - 1
    y = _hwc_to_bchw(g.clamp(0, 1)) * 2 - 1
    with torch.no_grad():
        return float(model(x, y)[0])
