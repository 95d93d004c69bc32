"""2D segmentation models: per-pixel 16-d embeddings and class logits at the frame size.

Every model is a :class:`SegModel`: ``forward(rgb, depth)`` with ``rgb [B, 3, H, W]`` in
[0, 1] and ``depth [B, 1, H, W]`` metres (0 = invalid; ignored by image-only models) returns
``(embedding [B, E, H, W], logits [B, C, H, W])``. ``classifier`` maps an embedding image to
logits; it is what a semantic map's rendered embeddings go through, so the map and the 2D
model speak the same language.

- :class:`DinoV2Head`: the SemGauss-SLAM front-end. A DINOv2 backbone (frozen), then the
  paper's head ``segmentation_conv``: upsample x2, 3x3 conv D -> E (the embedding every
  Gaussian stores), upsample to the frame, 3x3 conv E -> C (the classifier). Module names
  match the authors' release (``backbone.*``, ``segmentation_conv.{1,3}``).
- :class:`UNetSeg`: a small RGB-D U-Net (about 0.5 M parameters) that trains in minutes on
  CPU, with a per-pixel (1x1 conv) E -> C classifier.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sgtool.semantics.models.vit import PATCH, DinoV2, normalize_imagenet, tokens_to_grid

EMBED_DIM = 16


class SegModel(nn.Module):
    """Interface: ``forward(rgb, depth) -> (embedding, logits)``, ``classifier``."""

    arch: str = ""
    num_classes: int
    embed_dim: int
    classifier: nn.Module

    def embed(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """[B, 3, H, W] rgb in [0, 1] (+ [B, 1, H, W] depth) -> [B, E, H, W] embedding."""
        raise NotImplementedError

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> tuple[Tensor, Tensor]:
        emb = self.embed(rgb, depth)
        return emb, self.classifier(emb)

    def config(self) -> dict:
        """Constructor arguments, stored in the model file."""
        raise NotImplementedError

    def linear_classifier(self) -> nn.Linear:
        """The classifier as a per-pixel Linear(E -> C): a 1x1 conv exactly; a k x k conv by
        the sum of its taps, which is exact wherever the embedding is locally constant (how a
        semantic map labels a single Gaussian's embedding)."""
        conv = self.classifier
        head = nn.Linear(conv.in_channels, conv.out_channels)
        with torch.no_grad():
            head.weight.copy_(conv.weight.sum(dim=(2, 3)))
            head.bias.copy_(conv.bias)
        return head


def _fit_to_patches(rgb: Tensor, input_height: int) -> Tensor:
    """Resize [B, 3, H, W] so the height is ``input_height`` and the width keeps the aspect
    ratio, both rounded to multiples of the patch size (bilinear)."""
    _, _, h, w = rgb.shape
    hh = max(PATCH, round(input_height / PATCH) * PATCH)
    ww = max(PATCH, round(input_height * w / h / PATCH) * PATCH)
    if (hh, ww) == (h, w):
        return rgb
    return F.interpolate(rgb, size=(hh, ww), mode="bilinear", align_corners=False)


class DinoV2Head(SegModel):
    """DINOv2 backbone + the paper's two-conv head.

    Args:
        num_classes: C.
        size: backbone size, ``vits14`` or ``vitb14``.
        input_height: the frame is resized to this height (width by aspect, both multiples of
            14) before the backbone; ignored with ``authors_layout``.
        authors_layout: reproduce the SemGauss-SLAM release's preprocessing: RGB in [0, 1]
            without ImageNet normalisation, resized to the fixed ``authors_input_size``, and
            tokens reshaped to a grid without a transpose (see :func:`tokens_to_grid`).
        authors_input_size: (H, W) of that fixed input, multiples of 14.
    """

    arch = "dinov2-head"

    def __init__(
        self,
        num_classes: int,
        size: str = "vits14",
        embed_dim: int = EMBED_DIM,
        input_height: int = 224,
        authors_layout: bool = False,
        authors_input_size: tuple[int, int] = (518, 518),
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.embed_dim = embed_dim
        self.size = size
        self.input_height = input_height
        self.authors_layout = authors_layout
        self.authors_input_size = tuple(authors_input_size)
        self.backbone = DinoV2(size)
        width = self.backbone.embed_dim
        self.segmentation_conv = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
            nn.Conv2d(width, embed_dim, kernel_size=3, padding=1),
            nn.Identity(),  # the upsample to the frame size, done in embed() (size known there)
            nn.Conv2d(embed_dim, num_classes, kernel_size=3, padding=1),
        )
        self.backbone.requires_grad_(False)

    @property
    def classifier(self) -> nn.Module:  # type: ignore[override]
        # a view of segmentation_conv[3], not a second registration (keys stay the authors')
        return self.segmentation_conv[3]

    def backbone_grid(self, rgb: Tensor) -> Tensor:
        """[B, 3, H, W] in [0, 1] -> backbone feature grid [B, D, h, w]."""
        if self.authors_layout:
            x = F.interpolate(rgb, size=self.authors_input_size, mode="bilinear")
        else:
            x = normalize_imagenet(_fit_to_patches(rgb, self.input_height))
        tokens = self.backbone(x)
        h, w = x.shape[-2] // PATCH, x.shape[-1] // PATCH
        return tokens_to_grid(tokens, h, w, authors_layout=self.authors_layout)

    def embed(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        grid = self.backbone_grid(rgb)
        emb = self.segmentation_conv[1](self.segmentation_conv[0](grid))
        return F.interpolate(emb, size=rgb.shape[-2:], mode="bilinear", align_corners=False)

    def config(self) -> dict:
        return {
            "size": self.size,
            "embed_dim": self.embed_dim,
            "input_height": self.input_height,
            "authors_layout": self.authors_layout,
            "authors_input_size": list(self.authors_input_size),
        }

    def head_state_dict(self) -> dict[str, Tensor]:
        """The trainable part (everything but the backbone)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("backbone.")}


def _conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def valid_pixel_norms(embedding: Tensor, depth: Tensor | None) -> Tensor:
    """[E, H, W] embedding, [H, W] metres -> [M] L2 norms of the pixels with depth > 0 (every
    pixel when there is no depth or none is valid). The median of these is a model's
    embedding scale (``embedding_norm``; ``--semantics net`` divides targets by it)."""
    norms = embedding.norm(dim=0)
    if depth is not None and bool((depth > 0).any()):
        return norms[depth.to(norms.device) > 0]
    return norms.reshape(-1)


def depth_features(depth: Tensor, depth_scale_m: float) -> Tensor:
    """[B, 1, H, W] metres (0 = invalid) -> [B, 4, H, W]: depth / scale, validity, and the
    log-depth gradient along x and y (central differences, tanh-squashed, x W / 32 so that a
    plane gives about the same value at any resolution; 0 next to invalid pixels).

    The gradient of log depth is the surface's tilt independent of its distance, so floor,
    walls and table tops differ in it whatever their colour.
    """
    valid = (depth > 0).to(depth.dtype)
    logd = torch.log(depth.clamp_min(1e-3)) * valid
    pad_x = F.pad(logd, (1, 1, 0, 0), mode="replicate")
    pad_y = F.pad(logd, (0, 0, 1, 1), mode="replicate")
    vx = F.pad(valid, (1, 1, 0, 0), mode="replicate")
    vy = F.pad(valid, (0, 0, 1, 1), mode="replicate")
    gx = (pad_x[..., 2:] - pad_x[..., :-2]) * (vx[..., 2:] * vx[..., :-2])
    gy = (pad_y[..., 2:, :] - pad_y[..., :-2, :]) * (vy[..., 2:, :] * vy[..., :-2, :])
    scale = depth.shape[-1] / 32.0
    return torch.cat(
        [depth / depth_scale_m, valid, torch.tanh(gx * scale), torch.tanh(gy * scale)], dim=1
    )


class UNetSeg(SegModel):
    """An RGB-D U-Net for CPU training (about 1 M parameters for 13 classes).

    Input: rgb [B, 3, H, W] in [0, 1] and depth [B, 1, H, W] metres, made into 7 channels by
    :func:`depth_features`. A stride-2 stem works at half resolution; each further level
    halves it again (``widths[i]`` channels at 1/2^(i+1)), so with five widths the deepest
    features see the whole 160 x 120 frame (1/32 scale) and can tell a table top from the
    floor by context. The decoder climbs back to half resolution, is upsampled to the frame
    and meets a thin full-resolution branch (``full_width`` channels) that keeps edges of
    thin parts (lamp pole, chair legs); a 3x3 conv makes the 16-d embedding and a 1x1 conv
    (per pixel, so a semantic map's linear head can be exactly it) the class logits. H and
    W need not be powers of two (decoder features are resized to the skip connections).
    """

    arch = "cnn"

    def __init__(
        self,
        num_classes: int,
        embed_dim: int = EMBED_DIM,
        widths: tuple[int, ...] = (32, 48, 64, 96, 128),
        depth_scale_m: float = 3.0,
        full_width: int = 16,
    ) -> None:
        super().__init__()
        if len(widths) < 2:
            raise ValueError(f"UNetSeg needs at least two widths; got {widths}")
        self.num_classes = num_classes
        self.embed_dim = embed_dim
        self.widths = tuple(int(w) for w in widths)
        self.depth_scale_m = depth_scale_m
        self.full_width = full_width
        cin = 3 + 4
        w = self.widths
        self.stem = _conv_block(cin, w[0], stride=2)
        self.down = nn.ModuleList(_conv_block(w[i - 1], w[i]) for i in range(1, len(w)))
        self.up = nn.ModuleList(
            _conv_block(w[i] + w[i - 1], w[i - 1]) for i in range(len(w) - 1, 0, -1)
        )
        self.full = nn.Sequential(
            nn.Conv2d(cin, full_width, 3, padding=1, bias=False),
            nn.BatchNorm2d(full_width),
            nn.ReLU(inplace=True),
        )
        self.to_embedding = nn.Conv2d(w[0] + full_width, embed_dim, 3, padding=1)
        self.classifier = nn.Conv2d(embed_dim, num_classes, 1)

    def embed(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        if depth is None:
            depth = rgb.new_zeros((rgb.shape[0], 1, *rgb.shape[-2:]))
        x = torch.cat([rgb, depth_features(depth, self.depth_scale_m)], dim=1)
        skips = [self.stem(x)]
        for block in self.down:
            skips.append(block(F.max_pool2d(skips[-1], 2, ceil_mode=True)))
        y = skips.pop()
        for block in self.up:
            skip = skips.pop()
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = block(torch.cat([y, skip], dim=1))
        y = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.to_embedding(torch.cat([y, self.full(x)], dim=1))

    def config(self) -> dict:
        return {
            "embed_dim": self.embed_dim,
            "widths": list(self.widths),
            "depth_scale_m": self.depth_scale_m,
            "full_width": self.full_width,
        }


def build_model(arch: str, num_classes: int, config: dict | None = None) -> SegModel:
    """Construct an untrained model of ``arch`` (``cnn`` | ``dinov2-head``) from its config."""
    config = dict(config or {})
    if arch == "cnn":
        if "widths" in config:
            config["widths"] = tuple(config["widths"])
        return UNetSeg(num_classes, **config)
    if arch == "dinov2-head":
        if "authors_input_size" in config:
            config["authors_input_size"] = tuple(config["authors_input_size"])
        return DinoV2Head(num_classes, **config)
    raise ValueError(f"unknown segmentation architecture {arch!r}; use cnn or dinov2-head")
