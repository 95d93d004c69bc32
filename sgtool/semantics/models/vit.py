"""A pure-torch DINOv2 vision transformer whose ``state_dict`` uses the official key names.

The module tree mirrors facebookresearch/dinov2's ``DinoVisionTransformer`` (no registers), so
``dinov2_vits14_pretrain.pth`` / ``dinov2_vitb14_pretrain.pth`` load with ``strict=True``:

    cls_token [1, 1, D]   pos_embed [1, 1 + 37*37, D]   mask_token [1, D]
    patch_embed.proj      Conv2d(3, D, 14, stride 14)
    blocks.N.norm1        LayerNorm(D, eps 1e-6)
    blocks.N.attn.qkv     Linear(D, 3D)      blocks.N.attn.proj  Linear(D, D)
    blocks.N.ls1.gamma    [D] (LayerScale)
    blocks.N.norm2        LayerNorm(D)
    blocks.N.mlp.fc1      Linear(D, 4D)      blocks.N.mlp.fc2    Linear(4D, D)   (GELU)
    blocks.N.ls2.gamma    [D]
    norm                  LayerNorm(D)

The position embedding was trained on a 37 x 37 patch grid (518 px); other input sizes get it
resampled bicubically to their grid. Nothing is ever downloaded: weights come from a local file
(:mod:`sgtool.semantics.models.model_file`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PATCH = 14
#: the patch grid the official position embeddings were trained on (518 / 14)
PRETRAIN_GRID = 37
#: ImageNet statistics DINOv2 was trained with (RGB, inputs in [0, 1])
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ViTSpec:
    """Width, depth and heads of one DINOv2 size."""

    embed_dim: int
    depth: int
    num_heads: int


SPECS = {
    "vits14": ViTSpec(384, 12, 6),
    "vitb14": ViTSpec(768, 12, 12),
}


class PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=PATCH, stride=PATCH)

    def forward(self, x: Tensor) -> Tensor:  # [B, 3, H, W] -> [B, h*w, D]
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D]
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each [B, heads, N, D/heads]
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(nn.Module):
    """DINOv2 ViT-S/14 or ViT-B/14 backbone returning patch tokens.

    Args:
        size: ``"vits14"`` (D = 384) or ``"vitb14"`` (D = 768).

    ``forward(x)`` takes ``x: [B, 3, H, W]`` (already normalised, H and W multiples of 14) and
    returns the final-norm patch tokens ``[B, h*w, D]`` in row-major patch order, h = H / 14.
    """

    def __init__(self, size: str = "vits14") -> None:
        super().__init__()
        if size not in SPECS:
            raise ValueError(f"unknown DINOv2 size {size!r}; use one of {sorted(SPECS)}")
        spec = SPECS[size]
        self.size = size
        self.embed_dim = spec.embed_dim
        d = spec.embed_dim
        self.patch_embed = PatchEmbed(d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + PRETRAIN_GRID**2, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList(Block(d, spec.num_heads) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def interpolate_pos_embed(self, h: int, w: int) -> Tensor:
        """Position embeddings [1, 1 + h*w, D] for an h x w patch grid (bicubic resample)."""
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        n = patch_pos.shape[1]
        side = int(math.isqrt(n))
        if side * side != n:
            raise ValueError(f"pos_embed has {n} patch positions, not a square grid")
        if (h, w) == (side, side):
            return self.pos_embed
        grid = patch_pos.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        b, _, hh, ww = x.shape
        if hh % PATCH or ww % PATCH:
            raise ValueError(f"input {hh}x{ww} is not a multiple of the {PATCH}-pixel patch")
        h, w = hh // PATCH, ww // PATCH
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_embed(h, w)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)[:, 1:]


def normalize_imagenet(rgb: Tensor) -> Tensor:
    """[B, 3, H, W] RGB in [0, 1] -> ImageNet-normalised input."""
    mean = rgb.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = rgb.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (rgb - mean) / std


def tokens_to_grid(tokens: Tensor, h: int, w: int, authors_layout: bool = False) -> Tensor:
    """Patch tokens [B, h*w, D] -> feature grid [B, D, h, w].

    ``authors_layout=True`` reproduces the SemGauss-SLAM release, which reshapes the token
    tensor straight to [B, D, h, w] without moving the channel axis first (so channels and
    positions are mixed); its fine-tuned checkpoint expects exactly that.
    """
    b, n, d = tokens.shape
    if n != h * w:
        raise ValueError(f"{n} tokens do not form a {h}x{w} grid")
    if authors_layout:
        return tokens.reshape(b, d, h, w)
    return tokens.transpose(1, 2).reshape(b, d, h, w)
