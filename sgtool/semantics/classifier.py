"""The classifier head: rendered embedding (F) -> class logits (C)."""

from __future__ import annotations

import torch
from torch import Tensor


def make_classifier(prototypes: Tensor, init_scale: float = 10.0) -> torch.nn.Linear:
    """Linear(F -> C) initialised to ``init_scale x prototypes`` (bias 0), so argmax of a
    rendered prototype is already its class before any training; it is trained jointly in
    mapping. prototypes: [C, F]."""
    c, f = prototypes.shape
    head = torch.nn.Linear(f, c)
    with torch.no_grad():
        head.weight.copy_(prototypes * init_scale)
        head.bias.zero_()
    return head.to(prototypes.device)


def predict_labels(classifier: torch.nn.Linear, features: Tensor) -> Tensor:
    """[H, W] int64 argmax labels from rendered features [H, W, F]."""
    return classifier(features).argmax(-1)
