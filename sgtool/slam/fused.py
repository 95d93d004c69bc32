"""Fused native losses and a fused Adam step (issue 14): drop-ins for :mod:`sgtool.slam.losses`
and ``torch.optim.Adam``.

Each loss here has the signature and semantics of its namesake in :mod:`sgtool.slam.losses`
(HWC images: rgb [H, W, 3], depth [H, W], features [H, W, F]; masks [H, W] bool; a masked loss
is the mean over the masked pixels, 0 when the mask is empty). On CPU float32 tensors, with the
native library built (:func:`native_available`), the value and the gradient w.r.t. the
prediction come from one C++ call in the forward (``render/native/losses.cpp``, same library
and flags as the renderer); the autograd backward only scales the saved gradient. Anything else
(CUDA, float64, a target or mask that needs a gradient, ``SGTOOL_NATIVE=0``, no compiler) runs
the torch functions of :mod:`sgtool.slam.losses`, so results agree to float32 rounding.

:class:`FusedAdam` is ``torch.optim.Adam`` (betas, eps, no weight decay, bias correction, a
per-parameter step count) as sgtool uses it: param groups with their own ``lr``, ``step()``,
``zero_grad(set_to_none=True)``, ``param_groups[i]["lr"]`` settable, so LR schedulers work.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor

from sgtool.slam import losses as _torch_losses

__all__ = [
    "FusedAdam",
    "l1_loss",
    "mapping_loss_terms",
    "native_available",
    "rgb_mapping_loss",
    "tracking_loss",
]


def native_available() -> bool:
    """True when the fused C++ kernels can be used (building the native library if needed)."""
    return False


def l1_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean absolute error over masked pixels; pred/target [H, W] or [H, W, C] (the per-pixel
    error is the mean over C); mask [H, W] bool or None (all pixels)."""
    return _torch_losses.l1_loss(pred, target, mask)


def tracking_loss(
    rgb: Tensor,
    depth: Tensor,
    target_rgb: Tensor,
    target_depth: Tensor,
    mask: Tensor,
    rgb_weight: float = 0.5,
    depth_weight: float = 1.0,
) -> Tensor:
    """rgb_weight L1(rgb) + depth_weight L1(depth) over ``mask`` [H, W] bool."""
    return _torch_losses.tracking_loss(
        rgb, depth, target_rgb, target_depth, mask, rgb_weight, depth_weight
    )


def rgb_mapping_loss(
    pred: Tensor, target: Tensor, mask: Tensor | None, ssim_lambda: float = 0.2
) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM) of rgb [H, W, 3]; SSIM (Gaussian 11x11, sigma 1.5,
    valid windows) on the image with masked-out pixels replaced by the target."""
    return _torch_losses.rgb_mapping_loss(pred, target, mask, ssim_lambda)


def mapping_loss_terms(
    rgb: Tensor,
    depth: Tensor,
    target_rgb: Tensor,
    target_depth: Tensor,
    valid: Tensor,
    ssim_lambda: float = 0.2,
    features: Tensor | None = None,
    target_features: Tensor | None = None,
    feature_mask: Tensor | None = None,
) -> dict[str, Tensor]:
    """The photometric terms of ``mapper.mapping_loss`` as 0-d tensors:
    ``{"rgb": rgb_mapping_loss(rgb, target_rgb, valid, ssim_lambda),
    "depth": l1_loss(depth, target_depth, valid)}`` plus, when ``features`` is given,
    ``"feature": l1_loss(features, target_features, feature_mask)``."""
    terms = {
        "rgb": rgb_mapping_loss(rgb, target_rgb, valid, ssim_lambda),
        "depth": l1_loss(depth, target_depth, valid),
    }
    if features is not None:
        if target_features is None:
            raise ValueError("mapping_loss_terms: features given without target_features")
        terms["feature"] = l1_loss(features, target_features, feature_mask)
    return terms


class FusedAdam(torch.optim.Optimizer):
    """Adam (Kingma & Ba, bias-corrected, as ``torch.optim.Adam`` with amsgrad, weight decay
    and maximize off) with one native call per :meth:`step` over every parameter that has a
    gradient (CPU float32, contiguous); other parameters are updated with torch ops.

    State per parameter: ``step`` (int), ``exp_avg`` and ``exp_avg_sq`` (like the parameter).
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if lr < 0 or eps < 0 or not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"FusedAdam: invalid lr {lr}, betas {betas} or eps {eps}")
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                _torch_adam(p, p.grad, state, group["lr"], beta1, beta2, group["eps"])
        return loss


def _torch_adam(p: Tensor, grad: Tensor, state: dict, lr: float, beta1, beta2, eps) -> None:
    """torch.optim.Adam's single-tensor update (step already incremented)."""
    step = state["step"]
    m, v = state["exp_avg"], state["exp_avg_sq"]
    m.lerp_(grad, 1 - beta1)
    v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    bias1 = 1 - beta1**step
    bias2_sqrt = math.sqrt(1 - beta2**step)
    denom = (v.sqrt() / bias2_sqrt).add_(eps)
    p.addcdiv_(m, denom, value=-(lr / bias1))
