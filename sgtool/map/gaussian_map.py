"""GaussianMap: the parameters of isotropic semantic Gaussians.

Stored (optimised) parameters, N Gaussians, F embedding channels:
    means           [N, 3] world, metres
    log_radii       [N]    log of the isotropic standard deviation in metres
    rgb             [N, 3] colour (nominally [0, 1]; not squashed, as in SplaTAM)
    opacity_logits  [N]    opacity = sigmoid(opacity_logits)
    embeddings      [N, F] semantic embedding (F = 16 by default)

Bookkeeping (not optimised):
    anchors         [N] int64: the processed frame each Gaussian was born at (loop closure
                    moves it rigidly with that frame's pose correction); -1 = not yet
                    assigned (:meth:`GaussianMap.anchor_new` sets them); a map saved before
                    anchors existed loads anchored to frame 0

The derived radii and opacities are element-wise and independent of where an element sits in
its tensor (``exp``, and :func:`sigmoid`, not ``torch.sigmoid``, whose scalar tail loop rounds
differently from its vector loop), so a subset of the map renders bitwise like the full map.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

PARAM_NAMES = ("means", "log_radii", "rgb", "opacity_logits", "embeddings")
#: anchor of a Gaussian whose birth frame is not yet known (see :meth:`GaussianMap.anchor_new`)
UNANCHORED = -1


class _Sigmoid(torch.autograd.Function):
    """``1 / (1 + exp(-x))`` with torch's sigmoid backward, ``g (1 - s) s``."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        s = torch.reciprocal(torch.exp(-x) + 1.0)
        ctx.save_for_backward(s)
        return s

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (s,) = ctx.saved_tensors
        return torch.ops.aten.sigmoid_backward(grad, s)


def sigmoid(x: Tensor) -> Tensor:
    """The logistic function, element by element with the same operations wherever the
    element sits (``torch.sigmoid`` computes the last few elements of a tensor, and of each
    thread's chunk, in a scalar loop that rounds differently): a row's opacity does not depend
    on which other rows are in the tensor. Differentiable (torch's sigmoid backward)."""
    return _Sigmoid.apply(x)


class GaussianMap:
    """A set of isotropic Gaussians held as a dict of leaf tensors (``self.params``).

    The map owns no optimiser; strategies that add or remove Gaussians go through
    :meth:`append` / :meth:`keep` and the caller updates its optimiser state.
    """

    def __init__(self, params: dict[str, Tensor], anchors: Tensor | None = None):
        missing = [k for k in PARAM_NAMES if k not in params]
        if missing:
            raise ValueError(f"GaussianMap is missing parameters {missing}")
        n = params["means"].shape[0]
        for k in PARAM_NAMES:
            if params[k].shape[0] != n:
                raise ValueError(
                    f"GaussianMap parameter {k} has {params[k].shape[0]} rows, not {n}"
                )
        self.params = {k: params[k] for k in PARAM_NAMES}
        dev = params["means"].device
        if anchors is None:
            anchors = torch.full((n,), UNANCHORED, dtype=torch.int64, device=dev)
        elif anchors.shape != (n,):
            raise ValueError(f"GaussianMap anchors have shape {tuple(anchors.shape)}, not ({n},)")
        self.anchors = anchors.to(device=dev, dtype=torch.int64)

    # construction -------------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        means: Tensor,  # [N, 3]
        radii: Tensor,  # [N] metres
        rgb: Tensor,  # [N, 3]
        embeddings: Tensor,  # [N, F]
        opacity: float | Tensor = 0.5,
    ) -> GaussianMap:
        n = means.shape[0]
        op = torch.as_tensor(opacity, dtype=means.dtype, device=means.device).expand(n)
        op = op.clamp(1e-6, 1 - 1e-6)
        return cls(
            {
                "means": means.clone(),
                "log_radii": torch.log(radii.clamp_min(1e-8)).clone(),
                "rgb": rgb.clone(),
                "opacity_logits": torch.logit(op).clone(),
                "embeddings": embeddings.clone(),
            }
        )

    @classmethod
    def empty(cls, num_features: int = 16, device: str | torch.device = "cpu") -> GaussianMap:
        z = torch.zeros
        return cls(
            {
                "means": z((0, 3), device=device),
                "log_radii": z((0,), device=device),
                "rgb": z((0, 3), device=device),
                "opacity_logits": z((0,), device=device),
                "embeddings": z((0, num_features), device=device),
            }
        )

    # derived quantities (differentiable) ---------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def num_features(self) -> int:
        return int(self.params["embeddings"].shape[1])

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    @property
    def means(self) -> Tensor:
        return self.params["means"]

    @property
    def radii(self) -> Tensor:
        return torch.exp(self.params["log_radii"])

    @property
    def rgb(self) -> Tensor:
        return self.params["rgb"]

    @property
    def opacity(self) -> Tensor:
        return sigmoid(self.params["opacity_logits"])

    @property
    def embeddings(self) -> Tensor:
        return self.params["embeddings"]

    def render_inputs(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(means, radii, rgb, opacity, embeddings) in the order ``render`` takes them."""
        return self.means, self.radii, self.rgb, self.opacity, self.embeddings

    # editing -------------------------------------------------------------------------------
    def append(self, other: GaussianMap) -> None:
        """Concatenate ``other``'s Gaussians (detached leaves; gradients are reset)."""
        self.params = {
            k: torch.cat([self.params[k].detach(), other.params[k].detach().to(self.device)])
            for k in PARAM_NAMES
        }
        self.anchors = torch.cat([self.anchors, other.anchors.to(self.device)])

    def keep(self, mask: Tensor) -> None:
        """Keep only Gaussians where ``mask`` [N] bool is True."""
        self.params = {k: self.params[k].detach()[mask] for k in PARAM_NAMES}
        self.anchors = self.anchors[mask.to(self.anchors.device)]

    def anchor_new(self, frame_index: int) -> int:
        """Anchor the Gaussians not yet anchored (:data:`UNANCHORED`) to ``frame_index``
        (the frame that added them); returns how many."""
        new = self.anchors == UNANCHORED
        count = int(new.sum())
        if count:
            self.anchors = torch.where(
                new, torch.full_like(self.anchors, frame_index), self.anchors
            )
        return count

    def to(self, device: str | torch.device) -> GaussianMap:
        return GaussianMap({k: v.to(device) for k, v in self.params.items()}, self.anchors)

    def detached(self) -> GaussianMap:
        return GaussianMap(
            {k: v.detach().clone() for k, v in self.params.items()}, self.anchors.clone()
        )

    # persistence ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Tensor]:
        """The parameters (CPU, detached) plus ``anchors`` [N] int64."""
        out = {k: v.detach().cpu() for k, v in self.params.items()}
        out["anchors"] = self.anchors.cpu()
        return out

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> GaussianMap:
        """From :meth:`state_dict`; a state without ``anchors`` (saved before they existed)
        loads anchored to frame 0."""
        params = {
            k: state[k].float() if state[k].is_floating_point() else state[k] for k in PARAM_NAMES
        }
        anchors = state.get("anchors")
        if anchors is None:
            anchors = torch.zeros(params["means"].shape[0], dtype=torch.int64)
        return cls(params, torch.as_tensor(anchors, dtype=torch.int64))

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | Path) -> GaussianMap:
        return cls.from_state_dict(torch.load(path, map_location="cpu", weights_only=True))
