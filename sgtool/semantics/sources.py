"""Where per-pixel labels and feature targets come from (``--semantics gt|none``).

A :class:`SemanticSource` turns a frame's labels into (labels, feature_target). ``gt`` uses
the dataset labels and fixed class prototypes; ``none`` disables the semantic terms. A future
segmentation-network source implements the same two methods (the seam is :func:`make_source`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from sgtool.errors import ConfigError
from sgtool.semantics.prototypes import class_prototypes, feature_targets


class SemanticSource:
    """Interface: ``enabled``, ``num_classes``, ``targets(labels)``."""

    enabled: bool = False
    num_classes: int = 0
    prototypes: Tensor | None = None

    def targets(
        self, labels: Tensor | None, shape: tuple[int, int]
    ) -> tuple[Tensor | None, Tensor]:
        """labels [H, W] int64 or None -> (labels or None, feature target [H, W, F])."""
        raise NotImplementedError


class NoSemantics(SemanticSource):
    def __init__(self, num_features: int = 16, device: torch.device | str = "cpu"):
        self.num_features = num_features
        self.device = torch.device(device)

    def targets(self, labels, shape):
        return None, torch.zeros(*shape, self.num_features, device=self.device)


class GTSource(SemanticSource):
    """Dataset labels; feature target = prototype of the label (zeros where ignored)."""

    enabled = True

    def __init__(self, num_classes: int, num_features: int, seed: int, device="cpu"):
        self.num_classes = num_classes
        self.num_features = num_features
        self.device = torch.device(device)
        self.prototypes = class_prototypes(num_classes, num_features, seed).to(self.device)

    def targets(self, labels, shape):
        if labels is None:
            labels = torch.full(shape, -1, dtype=torch.long, device=self.device)
        return labels, feature_targets(labels, self.prototypes)


def make_source(
    name: str,
    class_names: list[str] | None,
    num_features: int,
    seed: int,
    device: torch.device | str = "cpu",
    sequence_path: str = "",
) -> SemanticSource:
    """Build the source named by ``--semantics`` (gt | none)."""
    if name == "none":
        return NoSemantics(num_features, device)
    if name == "gt":
        if not class_names:
            raise ConfigError(
                f"{sequence_path or 'the sequence'} has no semantic labels; use --semantics none"
            )
        return GTSource(len(class_names), num_features, seed, device)
    raise ConfigError(f"unknown semantics source {name!r}; use gt or none")
