"""Fixtures for the data-layer tests: an in-process CLI runner and tiny fabricated datasets."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    """Exit 2, exactly one stderr line starting with 'error:', no traceback, naming needles."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture
def one_line_error():
    return assert_one_line_error


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def fake_frames(n: int, w: int = 32, h: int = 24, seed: int = 0):
    """n random (rgb uint8 [h, w, 3], depth uint16 [h, w], labels uint8 [h, w], c2w [4, 4])."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        depth = rng.integers(500, 4000, size=(h, w)).astype(np.uint16)
        depth[0, 0] = 0
        labels = rng.integers(0, 5, size=(h, w)).astype(np.uint8)
        c2w = np.eye(4)
        c2w[:3, 3] = [0.1 * i, -0.05 * i, 0.02 * i]
        out.append((rgb, depth, labels, c2w))
    return out


def pose_line(m: np.ndarray) -> str:
    return " ".join(f"{x:.12g}" for x in m.ravel())


@pytest.fixture
def make_folder(tmp_path):
    """Write a generic-folder dataset of n frames (PNG colour), depth_scale 1000."""

    def make(n: int = 3, name: str = "seq") -> tuple[Path, list]:
        root = tmp_path / name
        frames = fake_frames(n)
        for i, (rgb, depth, labels, _) in enumerate(frames):
            write_rgb(root / "rgb" / f"{i}.png", rgb)
            write_png(root / "depth" / f"{i}.png", depth)
            write_png(root / "labels" / f"{i}.png", labels)
        (root / "poses.txt").write_text("\n".join(pose_line(f[3]) for f in frames) + "\n")
        h, w = frames[0][1].shape
        cam = {
            "width": w,
            "height": h,
            "fx": 30.0,
            "fy": 31.0,
            "cx": 15.5,
            "cy": 11.5,
            "depth_scale": 1000.0,
            "label_ignore": [0],
        }
        (root / "camera.json").write_text(json.dumps(cam))
        return root, frames

    return make


@pytest.fixture
def make_scannet(tmp_path):
    """Write a ScanNet-layout scene of n frames; colour at 2x the depth size; frame 1's pose
    is the -inf marker."""

    def make(n: int = 3) -> tuple[Path, list]:
        root = tmp_path / "scene0000_00"
        frames = fake_frames(n)
        for i, (rgb, depth, labels, c2w) in enumerate(frames):
            big = cv2.resize(
                rgb, (rgb.shape[1] * 2, rgb.shape[0] * 2), interpolation=cv2.INTER_NEAREST
            )
            write_rgb(root / "color" / f"{i}.png", big)  # lossless, so values compare
            write_png(root / "depth" / f"{i}.png", depth)
            write_png(root / "label-filt" / f"{i}.png", labels.astype(np.uint16))
            (root / "pose").mkdir(parents=True, exist_ok=True)
            m = np.full((4, 4), -np.inf) if i == 1 else c2w
            (root / "pose" / f"{i}.txt").write_text(
                "\n".join(" ".join(str(x) for x in row) for row in m) + "\n"
            )
        (root / "intrinsic").mkdir()
        k = np.array([[30.0, 0, 15.5, 0], [0, 31.0, 11.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        (root / "intrinsic" / "intrinsic_depth.txt").write_text(
            "\n".join(" ".join(str(x) for x in row) for row in k) + "\n"
        )
        return root, frames

    return make


@pytest.fixture
def make_semnerf(tmp_path):
    """Write a Semantic-NeRF Replica sequence of n frames (depth scale 1000)."""

    def make(n: int = 3) -> tuple[Path, list]:
        root = tmp_path / "room_0" / "Sequence_1"
        frames = fake_frames(n)
        for i, (rgb, depth, labels, _) in enumerate(frames):
            write_rgb(root / "rgb" / f"rgb_{i}.png", rgb)
            write_png(root / "depth" / f"depth_{i}.png", depth)
            write_png(root / "semantic_class" / f"semantic_class_{i}.png", labels)
        (root / "traj_w_c.txt").write_text("\n".join(pose_line(f[3]) for f in frames) + "\n")
        return root, frames

    return make


@pytest.fixture
def make_tum(tmp_path):
    """Write a TUM-layout sequence of n frames at 30 Hz with depth 5 ms later, ground truth at
    100 Hz, in a folder named like a freiburg3 sequence; the last colour image has no depth."""

    def make(n: int = 4, name: str = "rgbd_dataset_freiburg3_fake") -> tuple[Path, list]:
        root = tmp_path / name
        frames = fake_frames(n, w=640, h=480)
        t0 = 1000.0
        rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
        for i, (rgb, depth, _, _) in enumerate(frames):
            t = t0 + i / 30
            write_rgb(root / "rgb" / f"{t:.6f}.png", rgb)
            rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
            if i < n - 1:
                td = t + 0.005
                write_png(root / "depth" / f"{td:.6f}.png", depth)
                depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        gt = ["# timestamp tx ty tz qx qy qz qw"]
        for j in range(int(n / 30 * 100) + 5):
            t = t0 - 0.02 + j / 100
            gt.append(
                f"{t:.4f} {j * 0.01:.4f} 0.5 1.0 0 0 {np.sin(j * 0.01):.6f} {np.cos(j * 0.01):.6f}"
            )
        (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
        return root, frames

    return make


@pytest.fixture
def make_replica(tmp_path):
    """Write a Replica NICE-SLAM-layout scene of n frames with cam_params.json."""

    def make(n: int = 3) -> tuple[Path, list]:
        root = tmp_path / "room0"
        frames = fake_frames(n)
        for i, (rgb, depth, _, _) in enumerate(frames):
            write_rgb(root / "results" / f"frame{i:06d}.jpg", rgb)
            write_png(root / "results" / f"depth{i:06d}.png", depth)
        (root / "traj.txt").write_text("\n".join(pose_line(f[3]) for f in frames) + "\n")
        h, w = frames[0][1].shape
        cam = {
            "camera": {
                "w": w,
                "h": h,
                "fx": 30.0,
                "fy": 30.0,
                "cx": 15.5,
                "cy": 11.5,
                "scale": 6553.5,
            }
        }
        (root / "cam_params.json").write_text(json.dumps(cam))
        return root, frames

    return make
