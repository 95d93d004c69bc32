"""Microbenchmark of the fused losses and FusedAdam against the torch ones
(``sgtool bench losses``; the format is in docs/native.md).

Every case times forward + backward (losses) or one ``step()`` (Adam) of the torch version and
the fused version on the same seeded inputs, interleaved (torch, fused, fused, torch, ...) so
that both see the same machine load; the reported ms are medians, the ratio is torch / fused.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from sgtool.slam import fused, losses

#: mapper parameter groups: name, columns (0 = a vector) and the default learning rate
ADAM_GROUPS = (("means", 3, 1e-4), ("log_radii", 0, 1e-3), ("rgb", 3, 2.5e-3),
               ("opacity_logits", 0, 5e-2), ("embeddings", 16, 5e-3))  # fmt: skip


def _interleaved(a: Callable[[], None], b: Callable[[], None], repeats: int) -> tuple[float, float]:
    """Median ms of a() and b(), run alternately (a b b a a b ...) after one warm-up each."""
    a()
    b()
    ta, tb = [], []
    for i in range(repeats):
        for fn, out in ((a, ta), (b, tb)) if i % 2 == 0 else ((b, tb), (a, ta)):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(ta), statistics.median(tb)


def _loss_case(make_loss: Callable[[Any], torch.Tensor], leaves: list[torch.Tensor]):
    def run(mod: Any) -> None:
        for t in leaves:
            t.grad = None
        make_loss(mod).backward()

    return lambda: run(losses), lambda: run(fused)


def loss_cases(width: int, height: int, features: int, seed: int = 0):
    """(name, torch_fn, fused_fn) of the SLAM losses at one resolution (random images, a mask
    keeping ~80 % of the pixels)."""
    g = torch.Generator().manual_seed(seed)
    h, w = height, width
    rgb = torch.rand(h, w, 3, generator=g).requires_grad_()
    depth = (3 * torch.rand(h, w, generator=g)).requires_grad_()
    feat = torch.rand(h, w, features, generator=g).requires_grad_()
    t_rgb = (rgb.detach() + 0.05 * torch.randn(h, w, 3, generator=g)).clamp(0, 1)
    t_depth = depth.detach() + 0.01 * torch.randn(h, w, generator=g)
    t_feat = torch.rand(h, w, features, generator=g)
    mask = torch.rand(h, w, generator=g) < 0.8
    classes = 13  # the synthetic room's
    labels = torch.randint(0, classes, (h, w), generator=g)
    labels[torch.rand(h, w, generator=g) < 0.1] = -1
    head = torch.nn.Linear(features, classes)
    cases = {
        "tracking_loss": (
            lambda m: m.tracking_loss(rgb, depth, t_rgb, t_depth, mask, 0.5, 1.0),
            [rgb, depth],
        ),
        "rgb_mapping_loss": (lambda m: m.rgb_mapping_loss(rgb, t_rgb, mask, 0.2), [rgb]),
        "depth_l1": (lambda m: m.l1_loss(depth, t_depth, mask), [depth]),
        f"feature_l1_f{features}": (lambda m: m.l1_loss(feat, t_feat, mask), [feat]),
        f"semantic_loss_f{features}_c{classes}": (
            lambda m: m.semantic_loss(feat, t_feat, labels, mask, head, 0.01, 0.01)[0],
            [feat, head.weight, head.bias],
        ),
    }
    return [(name, *_loss_case(fn, leaves)) for name, (fn, leaves) in cases.items()]


def adam_case(gaussians: int, seed: int = 0):
    """(torch_fn, fused_fn): one optimiser step over the mapper's five parameter groups."""
    g = torch.Generator().manual_seed(seed)
    opts = []
    for cls in (torch.optim.Adam, fused.FusedAdam):
        groups = []
        for _name, cols, lr in ADAM_GROUPS:
            shape = (gaussians, cols) if cols else (gaussians,)
            p = torch.randn(shape, generator=g)
            p.grad = torch.randn(shape, generator=g)
            groups.append({"params": [p], "lr": lr})
        opts.append(cls(groups))
    return opts[0].step, opts[1].step


def bench_losses(
    resolutions: list[tuple[int, int]],
    gaussians: list[int],
    features: int = 16,
    repeats: int = 50,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per case: case, size, torch_ms, fused_ms, speedup (torch / fused), repeats."""
    rows = []
    for width, height in resolutions:
        for name, a, b in loss_cases(width, height, features, seed):
            ta, tb = _interleaved(a, b, repeats)
            rows.append(_row(name, f"{width}x{height}", ta, tb, repeats))
    for n in gaussians:
        a, b = adam_case(n, seed)
        ta, tb = _interleaved(a, b, repeats)
        rows.append(_row("adam_step", f"{n} gaussians", ta, tb, repeats))
    return rows


def _row(case: str, size: str, ta: float, tb: float, repeats: int) -> dict[str, Any]:
    return {
        "case": case,
        "size": size,
        "torch_ms": round(ta, 4),
        "fused_ms": round(tb, 4),
        "speedup": round(ta / tb, 2) if tb > 0 else None,
        "repeats": repeats,
        "native": fused.native_available(),
        "threads": torch.get_num_threads(),
    }
