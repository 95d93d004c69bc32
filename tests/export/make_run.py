"""Test helpers: run folders built directly (no SLAM) from known geometry.

``corner_scene`` is a room corner: a floor (z = 0, class 0) and a back wall (y = 2, class 1),
each densely covered by opaque Gaussians, seen by three cameras. Its exact surface is
``corner_gt_mesh``. ``write_run`` saves any GaussianMap + poses as a run folder through
``run_folder.save_checkpoint`` with a classifier whose argmax reproduces given labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sgtool.export.meshio import MeshData
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.run_folder import save_checkpoint, write_tum_trajectory

CLASS_NAMES = ["floor", "wall"]
CLASS_COLORS = [(152, 223, 138), (174, 199, 232)]
FLOOR_RGB = (0.8, 0.2, 0.2)
WALL_RGB = (0.2, 0.3, 0.8)
FLOOR_X, FLOOR_Y = (0.0, 2.0), (0.0, 2.0)  # floor: z = 0
WALL_Y, WALL_Z = 2.0, (0.0, 1.5)  # wall: y = 2, x in FLOOR_X


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w [4, 4] of an OpenCV camera (x right, y down, z forward) at ``eye`` facing ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = r, d, f, eye
    return c2w


@dataclass
class Scene:
    gmap: GaussianMap
    labels: np.ndarray  # [N] int64
    c2w: np.ndarray  # [T, 4, 4]
    camera: Camera


def corner_scene(
    spacing: float = 0.02, radius_factor: float = 0.5, num_features: int = 16
) -> Scene:
    """The room corner as Gaussians on a ``spacing`` grid (radius = radius_factor x spacing,
    opacity 0.95), seen by 3 cameras at 160x120."""
    xs = np.arange(FLOOR_X[0] + spacing / 2, FLOOR_X[1], spacing)
    ys = np.arange(FLOOR_Y[0] + spacing / 2, FLOOR_Y[1], spacing)
    zs = np.arange(WALL_Z[0] + spacing / 2, WALL_Z[1], spacing)
    fx, fy = np.meshgrid(xs, ys, indexing="ij")
    floor = np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)
    wx, wz = np.meshgrid(xs, zs, indexing="ij")
    wall = np.stack([wx.ravel(), np.full(wx.size, WALL_Y), wz.ravel()], 1)
    means = np.concatenate([floor, wall])
    labels = np.concatenate([np.zeros(len(floor), np.int64), np.ones(len(wall), np.int64)])
    rgb = np.where(labels[:, None] == 0, FLOOR_RGB, WALL_RGB)
    emb = np.zeros((len(means), num_features))
    emb[np.arange(len(means)), labels] = 1.0
    gmap = GaussianMap.from_points(
        torch.tensor(means, dtype=torch.float32),
        torch.full((len(means),), radius_factor * spacing, dtype=torch.float32),
        torch.tensor(rgb, dtype=torch.float32),
        torch.tensor(emb, dtype=torch.float32),
        opacity=0.95,
    )
    c2w = np.stack(
        [
            look_at((1.0, -0.6, 1.2), (1.0, 1.4, 0.3)),
            look_at((0.5, -0.4, 1.0), (1.1, 1.5, 0.4)),
            look_at((1.5, -0.4, 1.0), (0.9, 1.5, 0.4)),
        ]
    )
    return Scene(gmap, labels, c2w, Camera(160, 120, 125.0, 125.0, 79.5, 59.5))


def _grid(origin, u, v, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    o, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = o + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return verts, faces


def corner_gt_mesh(n: int = 10) -> MeshData:
    """The exact floor + wall rectangles, labelled and coloured like the scene."""
    fv, ff = _grid((0, 0, 0), (FLOOR_X[1], 0, 0), (0, FLOOR_Y[1], 0), n, n)
    wv, wf = _grid((0, WALL_Y, 0), (FLOOR_X[1], 0, 0), (0, 0, WALL_Z[1]), n, n)
    verts = np.concatenate([fv, wv])
    faces = np.concatenate([ff, wf + len(fv)])
    labels = np.concatenate([np.zeros(len(fv), np.int64), np.ones(len(wv), np.int64)])
    colors = np.asarray(CLASS_COLORS, dtype=np.uint8)[labels]
    return MeshData(verts, faces, colors, labels, list(CLASS_NAMES))


def classifier_for(num_features: int, num_classes: int) -> torch.nn.Linear:
    """Linear(F, C) with argmax(one_hot(c)) = c: weight = 10 * eye, bias 0."""
    head = torch.nn.Linear(num_features, num_classes)
    with torch.no_grad():
        head.weight.copy_(10.0 * torch.eye(num_classes, num_features))
        head.bias.zero_()
    return head


def write_run(
    run_dir: Path,
    gmap: GaussianMap,
    c2w: np.ndarray,
    camera: Camera,
    *,
    classifier: torch.nn.Linear | None = None,
    class_names: list[str] | None = None,
    class_colors: list[tuple[int, int, int]] | None = None,
    keyframes: list[int] | None = None,
    gt_c2w: np.ndarray | None = None,
) -> Path:
    """Save a run folder (checkpoint.pt + trajectory.txt [+ trajectory_gt.txt])."""
    run_dir = Path(run_dir)
    t = len(c2w)
    stamps = [float(i) / 30.0 for i in range(t)]
    save_checkpoint(
        run_dir,
        {
            "version": "test",
            "map": gmap.state_dict(),
            "c2w": np.asarray(c2w, dtype=np.float64),
            "timestamps": stamps,
            "keyframes": list(range(t)) if keyframes is None else keyframes,
            "classifier": None if classifier is None else classifier.state_dict(),
            "class_names": class_names,
            "class_colors": class_colors,
            "camera": camera.to_dict(),
            "next_frame": t,
            "config": {},
            "sequence": {"path": "", "format": "test", "start": 0, "stride": 1},
            "extra": {},
        },
    )
    write_tum_trajectory(run_dir / "trajectory.txt", stamps, c2w)
    if gt_c2w is not None:
        write_tum_trajectory(run_dir / "trajectory_gt.txt", stamps, gt_c2w)
    return run_dir


def corner_run(run_dir: Path, *, semantic: bool = True) -> tuple[Path, Scene]:
    """The corner scene saved as a run (with a classifier reproducing floor/wall labels)."""
    s = corner_scene()
    write_run(
        run_dir,
        s.gmap,
        s.c2w,
        s.camera,
        classifier=classifier_for(s.gmap.num_features, 2) if semantic else None,
        class_names=list(CLASS_NAMES) if semantic else None,
        class_colors=list(CLASS_COLORS) if semantic else None,
        gt_c2w=s.c2w,
    )
    return Path(run_dir), s
