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

import ctypes
import logging
import math
from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sgtool.slam import losses as _torch_losses

__all__ = [
    "FusedAdam",
    "l1_loss",
    "mapping_loss_terms",
    "native_available",
    "rgb_mapping_loss",
    "semantic_loss",
    "tracking_loss",
]

log = logging.getLogger(__name__)


#: C ABI version of the loss kernels (sg_losses_abi_version() in losses.cpp)
LOSSES_ABI_VERSION = 2

_state: dict[str, Any] = {"lib": None, "tried": False}


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    """Declare the argument types of the loss and Adam kernels of ``lib``."""
    if lib.sg_losses_abi_version() != LOSSES_ABI_VERSION:
        raise RuntimeError(
            f"native loss kernels have ABI {lib.sg_losses_abi_version()}, "
            f"expected {LOSSES_ABI_VERSION}"
        )
    i64, ptr, f32, f64, i32 = (
        ctypes.c_int64, ctypes.c_void_p, ctypes.c_float, ctypes.c_double, ctypes.c_int
    )  # fmt: skip
    lib.sg_l1_f32.argtypes = [i64, i64, ptr, ptr, ptr, ptr, ptr, i32]
    lib.sg_tracking_l1_f32.argtypes = [i64] + [ptr] * 5 + [f32, f32] + [ptr] * 3 + [i32]
    lib.sg_ssim_l1_f32.argtypes = [i64, i64, ptr, ptr, ptr, f32, f64, ptr, ptr, i32]
    lib.sg_adam_f32.argtypes = [i64] + [ptr] * 7 + [i32]
    lib.sg_semantic_f32.argtypes = [i64] * 3 + [ptr] * 6 + [f32, f32] + [ptr] * 4 + [i32]
    fns = (lib.sg_l1_f32, lib.sg_tracking_l1_f32, lib.sg_ssim_l1_f32, lib.sg_adam_f32)
    for fn in (*fns, lib.sg_semantic_f32):
        fn.restype = ctypes.c_int
    return lib


def _library() -> ctypes.CDLL | None:
    if not _state["tried"]:
        _state["tried"] = True
        from sgtool.render import native

        lib = native._library()
        if lib is not None:
            try:
                _state["lib"] = _bind(lib)
            except (AttributeError, RuntimeError) as exc:
                log.warning("fused native losses unavailable, using torch: %s", exc)
    return _state["lib"]


def native_available() -> bool:
    """True when the fused C++ kernels can be used (building the native library if needed;
    ``SGTOOL_NATIVE=0`` turns them off with the native renderer)."""
    return _library() is not None


def _check(rc: int, what: str) -> None:
    if rc == 2:
        raise MemoryError(f"fused native {what}: out of memory")
    if rc != 0:
        raise RuntimeError(f"fused native {what} failed (code {rc})")


def _native_ok(preds: tuple[Tensor, ...], targets: tuple[Tensor, ...], mask: Tensor | None) -> bool:
    """Native path: the library is there, everything is on the CPU, predictions and targets
    are float32, the mask is bool, and nothing but the predictions needs a gradient."""
    if _library() is None:
        return False
    for t in (*preds, *targets):
        if t.device.type != "cpu" or t.dtype != torch.float32:
            return False
    if any(t.requires_grad for t in targets):
        return False
    return mask is None or (mask.device.type == "cpu" and mask.dtype == torch.bool)


def _scaled(grad: Tensor | None, g: Tensor) -> Tensor | None:
    """The saved gradient times the upstream scalar ``g``; the saved tensor itself when g is 1
    (autograd clones before accumulating into a leaf when another reference exists)."""
    if grad is None:
        return None
    return grad if float(g) == 1.0 else grad * g


def _mask_ptr(mask: Tensor | None) -> tuple[Tensor | None, int | None]:
    if mask is None:
        return None, None
    m = mask.contiguous()
    return m, m.data_ptr()


class _L1(torch.autograd.Function):
    """Masked L1 (value and gradient from one native call)."""

    @staticmethod
    def forward(ctx, pred, target, mask):  # type: ignore[override]
        pred, target = pred.contiguous(), target.contiguous()
        channels = pred.shape[-1] if pred.ndim == 3 else 1
        npix = pred.numel() // max(channels, 1)
        m, mptr = _mask_ptr(mask)
        grad = torch.empty_like(pred) if ctx.needs_input_grad[0] else None
        out = (ctypes.c_double * 2)()
        rc = _library().sg_l1_f32(
            npix, channels, pred.data_ptr(), target.data_ptr(), mptr, out,
            None if grad is None else grad.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "l1_loss")
        ctx.save_for_backward(grad)
        return pred.new_tensor(out[0] / out[1] if npix else math.nan)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return _scaled(grad, g), None, None


def _l1_shapes_ok(pred: Tensor, target: Tensor, mask: Tensor | None) -> bool:
    if pred.shape != target.shape or pred.ndim not in (2, 3) or pred.numel() == 0:
        return False
    return mask is None or mask.shape == pred.shape[:2]


def l1_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean absolute error over masked pixels; pred/target [H, W] or [H, W, C] (the per-pixel
    error is the mean over C); mask [H, W] bool or None (all pixels)."""
    if _l1_shapes_ok(pred, target, mask) and _native_ok((pred,), (target,), mask):
        return _L1.apply(pred, target, mask)
    return _torch_losses.l1_loss(pred, target, mask)


class _TrackingL1(torch.autograd.Function):
    """rgb_weight L1(rgb) + depth_weight L1(depth): one native call for value and gradients."""

    @staticmethod
    def forward(ctx, rgb, depth, target_rgb, target_depth, mask, w_rgb, w_depth):  # type: ignore[override]
        rgb, depth = rgb.contiguous(), depth.contiguous()
        target_rgb, target_depth = target_rgb.contiguous(), target_depth.contiguous()
        m, mptr = _mask_ptr(mask)
        g_rgb = torch.empty_like(rgb) if ctx.needs_input_grad[0] else None
        g_depth = torch.empty_like(depth) if ctx.needs_input_grad[1] else None
        out = (ctypes.c_double * 3)()
        rc = _library().sg_tracking_l1_f32(
            depth.numel(), rgb.data_ptr(), depth.data_ptr(), target_rgb.data_ptr(),
            target_depth.data_ptr(), mptr, w_rgb, w_depth, out,
            None if g_rgb is None else g_rgb.data_ptr(),
            None if g_depth is None else g_depth.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "tracking_loss")
        ctx.save_for_backward(g_rgb, g_depth)
        return rgb.new_tensor((w_rgb * out[0] + w_depth * out[1]) / out[2])

    @staticmethod
    @once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        g_rgb, g_depth = ctx.saved_tensors
        return _scaled(g_rgb, g), _scaled(g_depth, g), None, None, None, None, None


def tracking_loss(
    rgb: Tensor,
    depth: Tensor,
    target_rgb: Tensor,
    target_depth: Tensor,
    mask: Tensor,
    rgb_weight: float = 0.5,
    depth_weight: float = 1.0,
) -> Tensor:
    """rgb_weight L1(rgb) + depth_weight L1(depth) over ``mask`` [H, W] bool; rgb [H, W, 3],
    depth [H, W]."""
    ok = (
        rgb.ndim == 3
        and rgb.shape[-1] == 3
        and rgb.numel() > 0
        and rgb.shape == target_rgb.shape
        and depth.shape == rgb.shape[:2] == target_depth.shape
        and (mask is None or mask.shape == depth.shape)
    )
    if ok and _native_ok((rgb, depth), (target_rgb, target_depth), mask):
        return _TrackingL1.apply(
            rgb, depth, target_rgb, target_depth, mask, float(rgb_weight), float(depth_weight)
        )
    return _torch_losses.tracking_loss(
        rgb, depth, target_rgb, target_depth, mask, rgb_weight, depth_weight
    )


#: the SSIM window (pixels); rgb_mapping_loss needs images at least this large
SSIM_WINDOW = 11


class _RgbMapping(torch.autograd.Function):
    """(1 - lambda) L1 + lambda (1 - SSIM): one native call for the value and the gradient."""

    @staticmethod
    def forward(ctx, pred, target, mask, ssim_lambda):  # type: ignore[override]
        pred, target = pred.contiguous(), target.contiguous()
        m, mptr = _mask_ptr(mask)
        h, w = pred.shape[:2]
        grad = torch.empty_like(pred) if ctx.needs_input_grad[0] else None
        out = (ctypes.c_double * 4)()
        rc = _library().sg_ssim_l1_f32(
            h, w, pred.data_ptr(), target.data_ptr(), mptr, 1 - ssim_lambda, ssim_lambda,
            out, None if grad is None else grad.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "rgb_mapping_loss")
        ctx.save_for_backward(grad)
        l1 = out[0] / out[1]
        ssim = out[2] / out[3]
        return pred.new_tensor((1 - ssim_lambda) * l1 + ssim_lambda * (1 - ssim))

    @staticmethod
    @once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return _scaled(grad, g), None, None, None


def rgb_mapping_loss(
    pred: Tensor, target: Tensor, mask: Tensor | None, ssim_lambda: float = 0.2
) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM) of rgb [H, W, 3]; SSIM (Gaussian 11x11, sigma 1.5,
    valid windows) on the image with masked-out pixels replaced by the target.

    Raises:
        ValueError: ``ssim_lambda > 0`` and the image is smaller than 11x11 pixels.
    """
    if ssim_lambda <= 0:
        return l1_loss(pred, target, mask)
    if pred.ndim == 3 and (pred.shape[0] < SSIM_WINDOW or pred.shape[1] < SSIM_WINDOW):
        raise ValueError(
            f"rgb_mapping_loss: SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} "
            f"pixels, got {pred.shape[1]}x{pred.shape[0]}; use ssim_lambda = 0 for smaller ones"
        )
    ok = pred.ndim == 3 and pred.shape[-1] == 3 and _l1_shapes_ok(pred, target, mask)
    if ok and _native_ok((pred,), (target,), mask):
        return _RgbMapping.apply(pred, target, mask, float(ssim_lambda))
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


class _Semantic(torch.autograd.Function):
    """w_feature L1(features) + w_ce CE(classifier(features)): one native call for the value
    and the gradients of the features and of the linear head (weight, bias)."""

    @staticmethod
    def forward(ctx, features, weight, bias, target, labels, mask, w_feature, w_ce):  # type: ignore[override]
        features, target = features.contiguous(), target.contiguous()
        weight = weight.contiguous()
        bias = None if bias is None else bias.contiguous()
        labels, m = labels.contiguous(), mask.contiguous()
        f = features.shape[-1]
        c = weight.shape[0]
        npix = features.numel() // f
        want = any(ctx.needs_input_grad[:3])
        g_feat = torch.empty_like(features) if want else None
        g_w = torch.empty_like(weight) if want else None
        g_b = None if bias is None or not want else torch.empty_like(bias)
        out = (ctypes.c_double * 3)()
        rc = _library().sg_semantic_f32(
            npix, f, c, features.data_ptr(), target.data_ptr(), labels.data_ptr(),
            m.data_ptr(), weight.data_ptr(), None if bias is None else bias.data_ptr(),
            w_feature, w_ce, out, None if g_feat is None else g_feat.data_ptr(),
            None if g_w is None else g_w.data_ptr(), None if g_b is None else g_b.data_ptr(),
            torch.get_num_threads(),
        )  # fmt: skip
        if rc == 3:
            raise ValueError(f"semantic_loss: a label is >= the classifier's {c} classes")
        _check(rc, "semantic_loss")
        ctx.save_for_backward(g_feat, g_w, g_b)
        feature, ce = out[0] / out[2], out[1] / out[2]
        terms = features.new_tensor([feature, ce])
        ctx.mark_non_differentiable(terms)
        return features.new_tensor(w_feature * feature + w_ce * ce), terms

    @staticmethod
    @once_differentiable
    def backward(ctx, g, _g_terms):  # type: ignore[override]
        g_feat, g_w, g_b = ctx.saved_tensors
        return _scaled(g_feat, g), _scaled(g_w, g), _scaled(g_b, g), None, None, None, None, None


def semantic_loss(
    features: Tensor,
    target: Tensor,
    labels: Tensor,
    valid: Tensor,
    classifier: torch.nn.Module,
    feature_weight: float = 0.01,
    ce_weight: float = 0.01,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`sgtool.slam.losses.semantic_loss`: ``(feature_weight * feature + ce_weight *
    ce, feature, ce)`` with ``feature = l1_loss(features, target, (labels >= 0) & valid)`` and
    ``ce = cross_entropy_loss(classifier(features), where(valid, labels, -1))``; features and
    target [H, W, F], labels [H, W] int64 (-1 = unlabelled), valid [H, W] bool, classifier
    Linear(F -> C). On CPU float32 with a Linear head, one native call gives the value and the
    gradients of features, head weight and bias (the two terms are not differentiable then:
    they are for logging).

    Raises:
        ValueError: a counted label is >= C (native path; torch raises its own error).
    """
    lin = isinstance(classifier, torch.nn.Linear)
    ok = (
        lin
        and features.ndim == 3
        and features.numel() > 0
        and features.shape == target.shape
        and labels.shape == valid.shape == features.shape[:2]
        and labels.dtype == torch.int64
        and labels.device.type == "cpu"
        and classifier.weight.shape == (classifier.weight.shape[0], features.shape[-1])
        and classifier.weight.dtype == torch.float32
        and classifier.weight.device.type == "cpu"
        and (classifier.bias is None or classifier.bias.dtype == torch.float32)
    )
    if ok and _native_ok((features,), (target,), valid):
        total, terms = _Semantic.apply(
            features, classifier.weight, classifier.bias, target, labels, valid,
            float(feature_weight), float(ce_weight),
        )  # fmt: skip
        return total, terms[0], terms[1]
    return _torch_losses.semantic_loss(
        features, target, labels, valid, classifier, feature_weight, ce_weight
    )


def _undecorated(method):
    """``method`` without torch's ``_disable_dynamo`` wrapper (functools.wraps keeps the
    original as ``__wrapped__``); as given when torch no longer wraps it."""
    return getattr(method, "__wrapped__", method)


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

    # torch.optim.Optimizer wraps these in torch._disable_dynamo, whose first call in a process
    # imports torch._dynamo (3-4 s of sympy & co., ~0.06 s/frame of a 60-frame run); FusedAdam
    # is never compiled, so it takes the same bodies undecorated.
    add_param_group = _undecorated(torch.optim.Optimizer.add_param_group)
    zero_grad = _undecorated(torch.optim.Optimizer.zero_grad)
    state_dict = _undecorated(torch.optim.Optimizer.state_dict)
    load_state_dict = _undecorated(torch.optim.Optimizer.load_state_dict)

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """One Adam step for every parameter with a gradient; returns ``closure()`` if given."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        native: list[tuple[Tensor, Tensor, dict, dict]] = []
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.grad.is_sparse:
                    raise RuntimeError("FusedAdam does not support sparse gradients")
                state = self.state[p]
                if not state:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                if _adam_native_ok(p, state):
                    native.append((p, p.grad, state, group))
                else:
                    _torch_adam(p, p.grad, state, group["lr"], beta1, beta2, group["eps"])
        if native:
            _native_adam(native)
        return loss


def _adam_native_ok(p: Tensor, state: dict) -> bool:
    g = p.grad
    return (
        _library() is not None
        and p.device.type == "cpu"
        and p.dtype == torch.float32
        and g.dtype == torch.float32
        and g.device.type == "cpu"
        and p.is_contiguous()
        and g.is_contiguous()
        and g.shape == p.shape
        and state["exp_avg"].is_contiguous()
        and state["exp_avg_sq"].is_contiguous()
    )


def _native_adam(items: list[tuple[Tensor, Tensor, dict, dict]]) -> None:
    """One native call updating every (param, grad, state, group) of ``items`` in place; the
    per-tensor scalars are formed in double as torch's Adam does, then rounded to float32."""
    n = len(items)
    ptrs = (ctypes.c_void_p * (4 * n))()
    sizes = (ctypes.c_int64 * n)()
    scalars = (ctypes.c_float * (5 * n))()
    neg_step = (ctypes.c_float * n)()
    for i, (p, g, state, group) in enumerate(items):
        beta1, beta2 = group["betas"]
        step = state["step"]
        sizes[i] = p.numel()
        ptrs[i] = p.data_ptr()
        ptrs[n + i] = g.data_ptr()
        ptrs[2 * n + i] = state["exp_avg"].data_ptr()
        ptrs[3 * n + i] = state["exp_avg_sq"].data_ptr()
        scalars[5 * i : 5 * i + 5] = [
            1 - beta1, beta2, 1 - beta2, math.sqrt(1 - beta2**step), group["eps"]
        ]  # fmt: skip
        neg_step[i] = -(group["lr"] / (1 - beta1**step))
    base = ctypes.addressof(ptrs)
    size = ctypes.sizeof(ctypes.c_void_p)
    rc = _library().sg_adam_f32(
        n, sizes, base, base + n * size, base + 2 * n * size, base + 3 * n * size,
        scalars, neg_step, torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, "Adam step")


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
