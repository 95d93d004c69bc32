"""Map correction: Gaussians move with their anchor frame, duplicates are removed."""

from __future__ import annotations

import numpy as np
import torch

from sgtool.map.gaussian_map import UNANCHORED, GaussianMap
from sgtool.slam.loop.correction import (
    corrected_trajectory,
    frame_corrections,
    merge_duplicates,
    move_gaussians,
    moved_frames,
)


def _map(means, anchors, radius=0.01) -> GaussianMap:
    n = len(means)
    g = GaussianMap.from_points(
        torch.tensor(means, dtype=torch.float32), torch.full((n,), radius),
        torch.rand(n, 3, generator=torch.Generator().manual_seed(0)), torch.zeros(n, 4),
    )  # fmt: skip
    g.anchors = torch.tensor(anchors, dtype=torch.int64)
    return g


def _pose(deg: float, t) -> np.ndarray:
    a = np.deg2rad(deg)
    p = np.eye(4)
    p[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    p[:3, 3] = t
    return p


def test_gaussians_move_rigidly_with_their_anchor_frame():
    poses = [_pose(0, [0, 0, 0]), _pose(5, [0.1, 0, 0]), _pose(10, [0.2, 0.05, 0])]
    old = {0: poses[0], 2: poses[2]}
    new = {0: poses[0], 2: _pose(12, [0.25, 0.02, 0.01])}
    after = corrected_trajectory(poses, old, new)
    np.testing.assert_array_equal(after[0], poses[0])
    np.testing.assert_allclose(after[2], new[2], atol=1e-12)
    deltas = frame_corrections(poses, after)
    assert moved_frames(deltas).tolist() == [False, True, True]

    means = np.array([[1.0, 0.5, 2.0], [0.3, -0.2, 1.5], [0.0, 0.1, 1.0], [2.0, 2.0, 2.0]])
    g = _map(means, [0, 1, 2, UNANCHORED])
    before = g.means.clone()
    assert move_gaussians(g, deltas) == 2
    for row, frame in ((1, 1), (2, 2)):
        want = deltas[frame][:3, :3] @ means[row] + deltas[frame][:3, 3]
        np.testing.assert_allclose(g.means[row].numpy(), want, atol=1e-6)
        # the Gaussian keeps its place in its anchor camera's frame
        cam_old = np.linalg.inv(poses[frame]) @ np.append(means[row], 1)
        cam_new = np.linalg.inv(after[frame]) @ np.append(g.means[row].double().numpy(), 1)
        np.testing.assert_allclose(cam_new, cam_old, atol=1e-6)
    # frame 0 did not move, and unanchored Gaussians follow frame 0: bit for bit
    assert torch.equal(g.means[0], before[0]) and torch.equal(g.means[3], before[3])


def test_duplicates_of_an_older_surface_are_removed():
    rng = np.random.default_rng(1)
    surface = np.c_[rng.uniform(0, 1, (200, 2)), np.full(200, 2.0)]
    first = surface  # mapped at frames 0..9
    second = surface + rng.normal(0, 0.002, surface.shape)  # the same wall again at frame 100
    neighbours = surface[:50] + [0.0, 0.0, 0.5]  # another surface, far from both
    means = np.r_[first, second, neighbours]
    anchors = [k % 10 for k in range(200)] + [100] * 200 + [101] * 50
    g = _map(means, anchors, radius=0.01)
    moved = np.zeros(102, dtype=bool)
    moved[100:] = True
    removed = merge_duplicates(g, moved, min_frame_gap=50)
    assert removed == 200
    assert sorted(set(g.anchors.tolist())) == [*range(10), 101]
    assert len(g) == 250

    g2 = _map(means, anchors, radius=0.01)
    assert merge_duplicates(g2, np.zeros(102, dtype=bool), min_frame_gap=50) == 0  # none moved
    g3 = _map(means, anchors, radius=0.01)
    assert merge_duplicates(g3, moved, min_frame_gap=200) == 0  # born too close in time


def test_anchors_survive_edits_and_state_dict():
    g = _map(np.zeros((3, 3)), [UNANCHORED] * 3)
    assert g.anchor_new(7) == 3 and g.anchors.tolist() == [7, 7, 7]
    g.append(_map(np.ones((2, 3)), [UNANCHORED] * 2))
    assert g.anchor_new(9) == 2 and g.anchors.tolist() == [7, 7, 7, 9, 9]
    g.keep(torch.tensor([True, False, True, False, True]))
    assert g.anchors.tolist() == [7, 7, 9]
    back = GaussianMap.from_state_dict(g.state_dict())
    assert back.anchors.tolist() == [7, 7, 9] and back.detached().anchors.tolist() == [7, 7, 9]
    old = {k: v for k, v in g.state_dict().items() if k != "anchors"}  # a map saved before
    assert GaussianMap.from_state_dict(old).anchors.tolist() == [0, 0, 0]


def test_corrected_trajectory_is_the_bundle_adjustment_rule_batched():
    """Same poses as slam/trajectory.propagate_corrections (frame-by-frame blending): moved and
    unmoved keyframes, blends between them, frames after the last keyframe."""
    from scipy.spatial.transform import Rotation

    from sgtool.slam.trajectory import propagate_corrections

    rng = np.random.default_rng(3)
    poses = []
    for j in range(47):
        p = np.eye(4)
        p[:3, :3] = Rotation.from_rotvec([0.0, 0.05 * j, 0.01 * j]).as_matrix()
        p[:3, 3] = [0.02 * j, 0.001 * j, 0.3]
        poses.append(p)
    keys = list(range(0, 45, 5))
    old = {k: poses[k] for k in keys}
    new = {}
    for k in keys:
        d = np.eye(4)
        if k not in (0, 15, 20):  # 15 and 20: an unmoved pair (frames between stay exactly)
            d[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.02).as_matrix()
            d[:3, 3] = rng.normal(size=3) * 0.01
        new[k] = d @ poses[k]
    want = propagate_corrections(poses, old, new)
    got = corrected_trajectory(poses, old, new)
    assert len(got) == len(want)
    for j, (a, b) in enumerate(zip(got, want, strict=True)):
        np.testing.assert_allclose(a, b, atol=1e-12, err_msg=f"frame {j}")
    for j in [0, *range(15, 21)]:  # unmoved keyframes and the frames between two: bit for bit
        assert np.array_equal(got[j], poses[j]), j
    assert not np.allclose(got[46], poses[46])  # after the last keyframe: moved with it
