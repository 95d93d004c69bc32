"""Fixed per-class prototype embeddings: the feature target without a feature network.

Each class c gets a unit vector p_c in R^F. With C <= F classes the prototypes are exactly
orthonormal (QR of a seeded Gaussian matrix); with more classes they are seeded random unit
vectors, which in 16-d are near-orthogonal (|cos| ~ 0.25 typical). A pixel's feature target
is the prototype of its ground-truth label, zero for ignored pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor


def class_prototypes(num_classes: int, num_features: int = 16, seed: int = 0) -> Tensor:
    """[C, F] float32 unit-norm prototypes, deterministic for (C, F, seed)."""
    g = torch.Generator().manual_seed(int(seed) + 7919)
    a = torch.randn(max(num_features, num_classes), num_features, generator=g, dtype=torch.float64)
    if num_classes <= num_features:
        q, _ = torch.linalg.qr(a[:num_features].T)  # [F, F] orthonormal columns
        protos = q.T[:num_classes]
    else:
        protos = a[:num_classes]
    protos = protos / protos.norm(dim=1, keepdim=True)
    return protos.float()


def feature_targets(labels: Tensor, prototypes: Tensor) -> Tensor:
    """Per-pixel targets [H, W, F] from labels [H, W] (int64, -1 = ignore -> zeros)."""
    valid = labels >= 0
    out = prototypes[labels.clamp(min=0)]
    return out * valid[..., None].to(out.dtype)
