"""Keyframe window selection by projected overlap."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgtool.geometry.camera import Camera
from sgtool.slam.keyframes import Keyframe, overlap_fractions, select_window

CAM = Camera(20, 16, 20.0, 20.0, 9.5, 7.5)


def _kf(i: int, c2w: torch.Tensor) -> Keyframe:
    z = torch.zeros(16, 20)
    return Keyframe(i, c2w.float(), torch.zeros(16, 20, 3), z, None, torch.zeros(16, 20, 4))


def _pose(tx: float = 0.0, yaw_deg: float = 0.0) -> torch.Tensor:
    a = np.radians(yaw_deg)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.tensor([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    c2w[0, 3] = tx
    return c2w


def test_overlap_fractions_known_geometry():
    depth = torch.full((16, 20), 2.0)  # fronto-parallel wall 2 m away
    kfs = [
        _kf(0, _pose()),
        _kf(1, _pose(tx=1.0)),
        _kf(2, _pose(yaw_deg=180)),
        _kf(3, _pose(tx=0.5)),
    ]
    frac = overlap_fractions(depth, _pose().float(), kfs, CAM, 10_000, np.random.default_rng(0))
    # the wall spans x in [-0.95, 1.05] m (u = 20 x / 2 + 9.5 in [0, 19] -> +-0.5 px margin)
    assert float(frac[0]) == pytest.approx(1.0)
    assert float(frac[2]) == 0.0  # looking away
    # shifted by 1 m the keyframe sees x in [0.05, 2.05]: half of the 20 columns
    assert float(frac[1]) == pytest.approx(0.5, abs=0.06)
    assert float(frac[3]) == pytest.approx(0.75, abs=0.06)


def test_select_window_orders_by_overlap_and_drops_non_overlapping():
    depth = torch.full((16, 20), 2.0)
    kfs = [
        _kf(0, _pose(tx=1.0)),
        _kf(1, _pose(yaw_deg=180)),
        _kf(2, _pose()),
        _kf(3, _pose(tx=0.5)),
    ]
    sel = select_window(depth, _pose().float(), kfs, CAM, k=3, num_samples=500, min_overlap=0.05)
    assert sel == [2, 3, 0]
    assert select_window(depth, _pose().float(), kfs, CAM, k=2) == [2, 3]
    assert select_window(depth, _pose().float(), kfs, CAM, k=0) == []
    assert select_window(depth, _pose().float(), [], CAM, k=3) == []


def test_set_c2w_detaches_and_casts():
    kf = _kf(0, _pose())
    new = _pose(tx=0.3).requires_grad_(True)
    kf.set_c2w(new * 1.0)
    assert kf.c2w.dtype == torch.float32 and not kf.c2w.requires_grad
    assert float(kf.c2w[0, 3]) == pytest.approx(0.3)


def test_overlap_fractions_of_many_keyframes_are_each_keyframes_own():
    """All keyframes in one batch give bitwise the fractions of one call per keyframe."""
    gen = torch.Generator().manual_seed(0)
    depth = torch.rand(16, 20, generator=gen) * 3 + 0.5
    kfs = [_kf(i, _pose(tx=0.3 * float(torch.randn(1, generator=gen)), yaw_deg=37.0 * i))
           for i in range(12)]  # fmt: skip
    cur = _pose(yaw_deg=10).float()
    frac = overlap_fractions(depth, cur, kfs, CAM, 200, np.random.default_rng(3))
    one = [overlap_fractions(depth, cur, [k], CAM, 200, np.random.default_rng(3)) for k in kfs]
    # bitwise by design: overlap_fractions projects with element-wise ops in a fixed order
    # (no matmul, no reduction across keyframes), so the batch cannot change a keyframe's sum
    assert torch.equal(frac, torch.cat(one))
    assert 0 < int((frac > 0).sum()) < len(kfs)
