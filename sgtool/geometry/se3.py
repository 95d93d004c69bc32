"""SE(3) helpers in torch, differentiable. Quaternions are (w, x, y, z), unit norm."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Args:
        q: [..., 4] quaternions (w, x, y, z); normalised here, so any non-zero q works.
    Returns:
        [..., 3, 3] rotation matrices.
    """
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: Tensor) -> Tensor:  # noqa: N803
    """Quaternions (w, x, y, z) with w >= 0 from [..., 3, 3] rotation matrices."""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack(
        [
            torch.stack(
                [
                    1 + t,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                ],
                -1,
            ),
        ],
        dim=-2,
    )  # [..., 4, 4]: row k is 4 * q_k * q
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    diag = torch.stack([1 + t, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def pose_from_quaternion_translation(q: Tensor, t: Tensor) -> Tensor:
    """4x4 rigid transform [R(q) t; 0 1] from q [..., 4] and t [..., 3], differentiable in both."""
    R = quaternion_to_matrix(q)  # noqa: N806
    top = torch.cat([R, t[..., :, None]], dim=-1)
    bottom = torch.zeros(q.shape[:-1] + (1, 4), dtype=q.dtype, device=q.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def c2w_to_w2c(c2w: Tensor) -> Tensor:
    """Invert rigid transforms [..., 4, 4] exactly (R^T, -R^T t), differentiable."""
    R = c2w[..., :3, :3]  # noqa: N806
    t = c2w[..., :3, 3:]
    Rt = R.transpose(-1, -2)  # noqa: N806
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    bottom = torch.zeros(c2w.shape[:-2] + (1, 4), dtype=c2w.dtype, device=c2w.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def rotation_angle_deg(a: Tensor, b: Tensor) -> float:
    """Angle (degrees) of the relative rotation between two [4, 4] poses."""
    r = a[:3, :3].T.double() @ b[:3, :3].double()
    c = ((torch.trace(r) - 1) / 2).clamp(-1.0, 1.0)
    return math.degrees(float(torch.arccos(c)))
