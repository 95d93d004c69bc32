"""SE(3) helpers: quaternion <-> matrix round trips, inversion, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from sgtool.geometry.se3 import (
    c2w_to_w2c,
    matrix_to_quaternion,
    pose_from_quaternion_translation,
    quaternion_to_matrix,
)


def test_quaternion_round_trip_and_orthonormality():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(500, 4, generator=g, dtype=torch.float64)
    R = quaternion_to_matrix(q)  # noqa: N806
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(500, dtype=torch.float64))
    q2 = matrix_to_quaternion(R)
    assert (q2[:, 0] >= 0).all()
    torch.testing.assert_close(quaternion_to_matrix(q2), R, atol=1e-12, rtol=0)


def test_known_rotation_about_z():
    a = math.radians(30)
    q = torch.tensor([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)], dtype=torch.float64)
    R = quaternion_to_matrix(q)  # noqa: N806
    expected = torch.tensor(
        [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(R, expected)


def test_inverse_and_gradient_of_pose():
    q = torch.tensor([0.9, 0.1, -0.2, 0.3], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64, requires_grad=True)
    c2w = pose_from_quaternion_translation(q, t)
    torch.testing.assert_close(c2w_to_w2c(c2w) @ c2w, torch.eye(4, dtype=torch.float64))
    torch.testing.assert_close(c2w_to_w2c(c2w), torch.linalg.inv(c2w))
    assert torch.autograd.gradcheck(
        lambda q, t: c2w_to_w2c(pose_from_quaternion_translation(q, t)), (q, t)
    )


def test_rotation_angle_between_poses():
    from sgtool.geometry.se3 import rotation_angle_deg

    q = torch.tensor([math.cos(math.radians(10)), 0.0, math.sin(math.radians(10)), 0.0])
    a = pose_from_quaternion_translation(q, torch.zeros(3))
    b = torch.eye(4)
    assert rotation_angle_deg(a, b) == pytest.approx(20.0, abs=1e-4)
    assert rotation_angle_deg(b, a) == pytest.approx(20.0, abs=1e-4)
    assert rotation_angle_deg(a, a) == pytest.approx(0.0, abs=1e-4)
