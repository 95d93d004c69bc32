"""Boxes, IoU and the two clustering methods on point sets with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.objects.boxes import Box, aabb_iou, aabb_of, box_corners, obb_of
from sgtool.objects.clustering import dbscan, voxel_components


def test_aabb_iou_of_known_boxes():
    a = Box(np.zeros(3), np.ones(3))
    b = Box(np.array([0.5, 0, 0]), np.array([1.5, 1, 1]))
    assert aabb_iou(a, b) == pytest.approx(0.5 / 1.5)
    assert aabb_iou(a, a) == pytest.approx(1.0)
    assert aabb_iou(a, Box(np.full(3, 2.0), np.full(3, 3.0))) == 0.0


def test_aabb_pad_and_trim():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(2000, 3))
    box = aabb_of(pts, pad=0.1)
    np.testing.assert_allclose(box.min, pts.min(0) - 0.1)
    np.testing.assert_allclose(box.max, pts.max(0) + 0.1)
    stray = np.concatenate([pts, [[3.0, 3.0, 3.0]]])
    assert aabb_of(stray).max[0] == 3.0
    assert aabb_of(stray, trim=0.01).max[0] < 1.0


def test_obb_recovers_a_yawed_box():
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.5, 0.5, size=(5000, 3)) * [2.0, 0.6, 1.0]
    yaw = np.deg2rad(30)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    pts = local @ rot.T + [1.0, 2.0, 0.5]
    obb = obb_of(pts)
    assert sorted(obb.extent[:2]) == pytest.approx([0.6, 2.0], abs=0.01)
    assert obb.extent[2] == pytest.approx(1.0, abs=0.01)
    np.testing.assert_allclose(obb.centre, [1.0, 2.0, 0.5], atol=0.01)
    assert obb.rotation[:, 2] == pytest.approx([0, 0, 1])
    np.testing.assert_allclose(obb.rotation.T @ obb.rotation, np.eye(3), atol=1e-9)
    long_axis = obb.rotation[:, int(np.argmax(obb.extent[:2]))]
    assert abs(long_axis @ rot[:, 0]) == pytest.approx(1.0, abs=1e-3)
    corners = box_corners(obb)
    assert corners.shape == (8, 3)
    assert np.all(np.abs((corners - obb.centre) @ obb.rotation) <= obb.extent / 2 + 1e-9)


@pytest.mark.parametrize("split", [dbscan, voxel_components])
def test_two_blobs_and_a_speck(split):
    rng = np.random.default_rng(2)
    a = rng.normal([0, 0, 0], 0.05, size=(400, 3))
    b = rng.normal([1, 0, 0], 0.05, size=(200, 3))
    speck = rng.normal([0, 2, 0], 0.005, size=(5, 3))
    labels = split(np.concatenate([a, b, speck]), 0.08, min_size=20)
    assert labels.shape == (605,)
    assert (labels[:400] == 0).mean() > 0.97  # the bigger part is 0
    assert (labels[400:600] == 1).mean() > 0.97
    assert np.all(labels[600:] == -1)  # too small
    assert split(np.zeros((0, 3)), 0.08, min_size=1).shape == (0,)


def test_voxel_components_join_a_chain_and_split_a_gap():
    chain = np.stack([np.arange(0, 2, 0.03), np.zeros(67), np.zeros(67)], 1)
    far = chain + [0, 0.5, 0]
    labels = voxel_components(np.concatenate([chain, far]), 0.05)
    assert len(set(labels[:67])) == 1 and len(set(labels[67:])) == 1
    assert labels[0] != labels[-1]
