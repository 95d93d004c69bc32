"""Where per-pixel labels and feature targets come from (``--semantics gt|none|net``).

A :class:`SemanticSource` turns a frame (its colour, depth and dataset labels) into
(labels, feature_target) and builds the map's classifier head. ``gt`` uses the dataset labels
and fixed class prototypes; ``none`` disables the semantic terms; ``net`` runs a 2D
segmentation model (:mod:`sgtool.semantics.models`): its 16-d embedding, divided by the
model's typical embedding norm, is the feature target, its argmax the labels, its classifier
(with that norm folded into the weights, so the logits are the model's) the map's head
(frozen), and dataset labels are only used for evaluation. The seam is :func:`make_source`.

Why the division: the map's embeddings are optimised with the same Adam step size in every
mode, and prototypes are unit vectors. A model's raw embedding is some 20x longer, so at that
step size a Gaussian's embedding could move only a few per cent of its length over a whole
run: it kept the value it was born with (the model's prediction at the image border, where
new geometry enters), and later views that saw it clearly could not correct it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sgtool.errors import ConfigError
from sgtool.semantics.classifier import make_classifier
from sgtool.semantics.prototypes import class_prototypes, feature_targets


class SemanticSource:
    """Interface: ``enabled``, ``num_classes``, ``class_names``, ``targets(...)``,
    ``make_classifier(...)``. Only the ``gt`` source has class ``prototypes``."""

    enabled: bool = False
    num_classes: int = 0
    class_names: list[str] | None = None
    prototypes: Tensor | None = None
    #: whether mapping may train the classifier head
    train_classifier: bool = True

    def targets(
        self,
        labels: Tensor | None,
        shape: tuple[int, int],
        rgb: Tensor | None = None,
        depth: Tensor | None = None,
        frame_index: int | None = None,
    ) -> tuple[Tensor | None, Tensor]:
        """A frame -> (labels [H, W] int64 or None, feature target [H, W, F]).

        Args:
            labels: the dataset's labels [H, W] (-1 = void) or None.
            shape: (H, W).
            rgb: [H, W, 3] in [0, 1]; depth: [H, W] metres (what a 2D model looks at).
            frame_index: the SLAM frame index (lets a source cache per frame).
        """
        raise NotImplementedError

    def make_classifier(self, init_scale: float) -> torch.nn.Linear | None:
        """The map's classifier head Linear(F -> C), or None without semantics."""
        return None

    @property
    def needs_calibration(self) -> bool:
        """Whether :meth:`calibrate` must see the run's first frame before
        :meth:`make_classifier` and :meth:`targets`."""
        return False

    def calibrate(self, rgb: Tensor, depth: Tensor | None, frame_index: int = 0) -> None:
        """Look at the run's first frame (no-op unless :attr:`needs_calibration`)."""


class NoSemantics(SemanticSource):
    def __init__(self, num_features: int = 16, device: torch.device | str = "cpu"):
        self.num_features = num_features
        self.device = torch.device(device)

    def targets(self, labels, shape, rgb=None, depth=None, frame_index=None):
        return None, torch.zeros(*shape, self.num_features, device=self.device)


class GTSource(SemanticSource):
    """Dataset labels; feature target = prototype of the label (zeros where ignored)."""

    enabled = True

    def __init__(
        self, num_classes: int, num_features: int, seed: int, device="cpu",
        class_names: list[str] | None = None,
    ):  # fmt: skip
        self.num_classes = num_classes
        self.num_features = num_features
        self.class_names = class_names
        self.device = torch.device(device)
        self.prototypes = class_prototypes(num_classes, num_features, seed).to(self.device)

    def targets(self, labels, shape, rgb=None, depth=None, frame_index=None):
        if labels is None:
            labels = torch.full(shape, -1, dtype=torch.long, device=self.device)
        return labels, feature_targets(labels, self.prototypes)

    def make_classifier(self, init_scale: float) -> torch.nn.Linear:
        return make_classifier(self.prototypes, init_scale)


class NetSource(SemanticSource):
    """A 2D segmentation model's embedding and argmax labels (``--semantics net``).

    The model runs once per frame index (a small LRU cache serves the repeated calls of
    keyframes and bundle adjustment); dataset labels are ignored here. Feature targets are the
    model's embedding / ``embedding_scale``: the model file's ``embedding_norm`` (median
    per-pixel L2 norm, written by ``sgtool train-seg``) or, for files without it, the median
    over the valid-depth pixels of the run's first frame (:meth:`calibrate`).
    """

    enabled = True
    train_classifier = False

    def __init__(
        self, model_path: str, backbone_weights: str | None, num_features: int,
        device: torch.device | str = "cpu", cache_frames: int = 8,
        min_confidence: float = 0.0, border_px: int = 0,
    ):  # fmt: skip
        from sgtool.semantics.models import load_model

        self.model, names, self.meta = load_model(model_path, backbone_weights or None)
        if self.model.embed_dim != num_features:
            raise ConfigError(
                f"{model_path} gives {self.model.embed_dim}-channel embeddings but "
                f"semantics.num_features is {num_features}; set --set "
                f"semantics.num_features={self.model.embed_dim}"
            )
        self.device = torch.device(device)
        self.model.to(self.device).requires_grad_(False)
        self.class_names = names
        self.num_classes = len(names)
        self.num_features = num_features
        self.seconds = 0.0  # time spent in the model
        self._cache: dict[int, tuple[Tensor, Tensor]] = {}
        self._cache_frames = cache_frames
        self.min_confidence = float(min_confidence)
        self.border_px = int(border_px)
        norm = self.meta.get("embedding_norm")
        self.embedding_scale: float | None = float(norm) if norm else None

    @property
    def needs_calibration(self) -> bool:
        return self.embedding_scale is None

    def calibrate(self, rgb: Tensor, depth: Tensor | None, frame_index: int = 0) -> None:
        from sgtool.semantics.models.heads import valid_pixel_norms

        if self.embedding_scale is not None:
            return
        logits, emb = self._forward(rgb, depth)
        norms = valid_pixel_norms(emb.permute(2, 0, 1), depth)
        self.embedding_scale = max(float(norms.median()), 1e-6)
        self._remember(frame_index, self._targets_of(logits, emb))  # frame 0 runs once

    def _scale(self) -> float:
        if self.embedding_scale is None:
            raise RuntimeError("NetSource.calibrate must run before targets / make_classifier")
        return self.embedding_scale

    @torch.no_grad()
    def predict(self, rgb: Tensor, depth: Tensor | None) -> tuple[Tensor, Tensor]:
        """rgb [H, W, 3], depth [H, W] -> (labels [H, W] int64, embedding [H, W, E])."""
        logits, emb = self._forward(rgb, depth)
        return logits.argmax(0), emb

    @torch.no_grad()
    def _forward(self, rgb: Tensor, depth: Tensor | None) -> tuple[Tensor, Tensor]:
        """rgb [H, W, 3], depth [H, W] -> (logits [C, H, W], embedding [H, W, E])."""
        import time

        t0 = time.perf_counter()
        x = rgb.to(self.device).float().permute(2, 0, 1)[None]
        d = None if depth is None else depth.to(self.device).float()[None, None]
        emb, logits = self.model(x, d)
        self.seconds += time.perf_counter() - t0
        return logits[0], emb[0].permute(1, 2, 0).contiguous()

    def _targets_of(self, logits: Tensor, emb: Tensor) -> tuple[Tensor, Tensor]:
        """(mapping labels, feature target) of one forward pass: the argmax with -1 (no
        semantic loss there) where the model is below ``min_confidence`` or within
        ``border_px`` of the frame's edge, and the embedding / the scale."""
        labels = logits.argmax(0)
        if self.min_confidence > 0:
            labels[logits.softmax(0).amax(0) < self.min_confidence] = -1
        b = self.border_px
        if b > 0:
            labels[:b] = -1
            labels[-b:] = -1
            labels[:, :b] = -1
            labels[:, -b:] = -1
        return labels, emb / self._scale()

    def _remember(self, frame_index: int | None, out: tuple[Tensor, Tensor]) -> None:
        if frame_index is None:
            return
        if len(self._cache) >= self._cache_frames:
            self._cache.pop(next(iter(self._cache)))
        self._cache[frame_index] = out

    def targets(self, labels, shape, rgb=None, depth=None, frame_index=None):
        if rgb is None:
            raise ValueError("the net semantic source needs the frame's colour")
        if frame_index is not None and frame_index in self._cache:
            return self._cache[frame_index]
        out = self._targets_of(*self._forward(rgb, depth))
        self._remember(frame_index, out)
        return out

    def make_classifier(self, init_scale: float) -> torch.nn.Linear:
        head = self.model.linear_classifier().to(self.device)
        with torch.no_grad():
            head.weight.mul_(self._scale())  # logits of emb / scale are the model's logits
        return head.requires_grad_(False)


def make_source(
    name: str,
    class_names: list[str] | None,
    num_features: int,
    seed: int,
    device: torch.device | str = "cpu",
    sequence_path: str = "",
    seg_model: str = "",
    backbone_weights: str = "",
    net_min_confidence: float = 0.0,
    net_border_px: int = 0,
) -> SemanticSource:
    """Build the source named by ``--semantics`` (gt | none | net)."""
    if name == "none":
        return NoSemantics(num_features, device)
    if name == "gt":
        if not class_names:
            raise ConfigError(
                f"{sequence_path or 'the sequence'} has no semantic labels; use --semantics none"
            )
        return GTSource(len(class_names), num_features, seed, device, list(class_names))
    if name == "net":
        if not seg_model:
            raise ConfigError("--semantics net needs a model file: add --seg-model FILE")
        return NetSource(
            seg_model, backbone_weights, num_features, device,
            min_confidence=net_min_confidence, border_px=net_border_px,
        )  # fmt: skip
    raise ConfigError(f"unknown semantics source {name!r}; use gt, none or net")
