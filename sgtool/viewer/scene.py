"""What the viewer draws, as plain numpy arrays (no viser here, so it is testable alone).

N Gaussians, C classes, T frames. Colours are float RGB in [0, 1]; positions world metres;
poses c2w in OpenCV axes (x right, y down, z forward), which is also viser's camera convention.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgtool.viewer.objects import ObjectBox

COLOR_MODES = ("rgb", "semantic")
#: frustum colours (uint8 RGB) of the estimated and ground-truth trajectories and keyframes
EST_COLOR = (230, 120, 20)
GT_COLOR = (40, 160, 60)
KEYFRAME_COLOR = (220, 30, 30)
CURRENT_COLOR = (20, 90, 230)
LOOP_COLOR = (200, 40, 200)  # pose-graph loop edges


@dataclass
class Trajectory:
    """A named camera path: c2w poses [T, 4, 4] and which of its frames are keyframes."""

    name: str
    c2w: np.ndarray  # [T, 4, 4] float64
    keyframes: list[int] = field(default_factory=list)
    color: tuple[int, int, int] = EST_COLOR


@dataclass
class MapScene:
    """Everything one view of a map shows.

    Attributes:
        centres: [N, 3] float32 Gaussian centres, metres.
        radii: [N] float32 isotropic standard deviations, metres.
        rgb: [N, 3] float32 colours in [0, 1].
        opacity: [N] float32 in [0, 1].
        labels: [N] int64 class id per Gaussian (-1 = none), or None without a classifier.
        class_names: C names (class id -> name); empty without semantics.
        class_colors: [C + 1, 3] uint8, row c = class c, last row = unlabelled grey.
        trajectories: estimated first, then ground truth when present.
        objects: object boxes from ``objects.json`` (may be empty).
        loop_edges: [E, 2, 3] float32 pose-graph loop edges (camera centre pairs, metres).
        aspect, fov_y: frustum shape (width / height, vertical field of view in radians).
    """

    centres: np.ndarray
    radii: np.ndarray
    rgb: np.ndarray
    opacity: np.ndarray
    labels: np.ndarray | None = None
    class_names: list[str] = field(default_factory=list)
    class_colors: np.ndarray = field(default_factory=lambda: np.zeros((1, 3), np.uint8))
    trajectories: list[Trajectory] = field(default_factory=list)
    objects: list[ObjectBox] = field(default_factory=list)
    loop_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3), np.float32))
    aspect: float = 4.0 / 3.0
    fov_y: float = 1.0

    def __len__(self) -> int:
        return int(self.centres.shape[0])

    @property
    def has_semantics(self) -> bool:
        return self.labels is not None and len(self.class_names) > 0

    def covariances(self, index: np.ndarray | None = None) -> np.ndarray:
        """[M, 3, 3] float32 isotropic covariances r^2 I (metres^2) of the rows ``index``."""
        r = self.radii if index is None else self.radii[index]
        return (r.astype(np.float32) ** 2)[:, None, None] * np.eye(3, dtype=np.float32)

    def colors(self, mode: str, index: np.ndarray | None = None) -> np.ndarray:
        """[M, 3] float32 colours of the rows ``index``: the map's rgb or the class colours."""
        if mode not in COLOR_MODES:
            raise ValueError(f"unknown colour mode {mode!r}; use one of {COLOR_MODES}")
        if mode == "rgb" or self.labels is None:
            rgb = self.rgb if index is None else self.rgb[index]
            return np.clip(rgb, 0.0, 1.0).astype(np.float32)
        labels = self.labels if index is None else self.labels[index]
        c = len(self.class_colors) - 1
        idx = np.where((labels >= 0) & (labels < c), labels, -1)
        return self.class_colors[idx].astype(np.float32) / 255.0

    def groups(self) -> dict[int, np.ndarray]:
        """Row indices per class id (every Gaussian under -1 without semantics).

        Classes with no Gaussian are left out; ids outside 0..C-1 go to -1."""
        if self.labels is None:
            return {-1: np.arange(len(self))}
        c = len(self.class_names)
        lab = np.where((self.labels >= 0) & (self.labels < c), self.labels, -1)
        return {int(k): np.flatnonzero(lab == k) for k in np.unique(lab)}

    def class_name(self, class_id: int) -> str:
        if 0 <= class_id < len(self.class_names):
            return self.class_names[class_id]
        return "unlabelled" if self.labels is not None else "all"

    def centre_and_extent(self) -> tuple[np.ndarray, float]:
        """Robust centre [3] (median) and size (metres) of the map, for the first camera."""
        pts = self.centres
        if len(pts) == 0:
            pts = np.concatenate([t.c2w[:, :3, 3] for t in self.trajectories] or [np.zeros((1, 3))])
        lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
        return np.median(pts, axis=0), float(max(np.linalg.norm(hi - lo), 1e-3))

    def up_direction(self) -> np.ndarray:
        """[3] world "up": minus the mean camera y axis (OpenCV y points down), else +z."""
        ys = [t.c2w[:, :3, 1] for t in self.trajectories if len(t.c2w)]
        if ys:
            up = -np.concatenate(ys).mean(0)
            n = np.linalg.norm(up)
            if n > 1e-6:
                return up / n
        return np.array([0.0, 0.0, 1.0])


def c2w_to_wxyz_position(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz [4], position [3]) of one c2w [4, 4] pose: the rotation as a unit quaternion."""
    r = np.asarray(c2w, dtype=np.float64)[:3, :3]
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return (q if q[0] >= 0 else -q), np.asarray(c2w, dtype=np.float64)[:3, 3].copy()


def gt_in_map_frame(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """Ground-truth poses [T, 4, 4] moved into the map's frame by matching the first poses.

    SLAM starts at its own origin; ``est[0] @ inv(gt[0])`` takes the ground truth there, so both
    paths start at the same camera and their divergence is the drift."""
    est_c2w, gt_c2w = np.asarray(est_c2w), np.asarray(gt_c2w)
    if len(est_c2w) == 0 or len(gt_c2w) == 0:
        return gt_c2w.copy()
    anchor = est_c2w[0] @ np.linalg.inv(gt_c2w[0])
    return anchor @ gt_c2w


def frames_to_draw(num_frames: int, keyframes: Sequence[int], max_frustums: int) -> list[int]:
    """Frame indices to draw as frustums: every keyframe plus evenly spread others, at most
    ``max_frustums`` in all (keyframes first), always including the last frame."""
    if num_frames <= 0:
        return []
    kf = sorted({k for k in keyframes if 0 <= k < num_frames})
    if len(kf) >= max_frustums:
        step = len(kf) / max_frustums
        kf = [kf[int(i * step)] for i in range(max_frustums)]
    room = max(max_frustums - len(kf), 1)
    others = np.unique(np.linspace(0, num_frames - 1, min(room, num_frames)).round().astype(int))
    return sorted(set(kf) | {int(i) for i in others} | {num_frames - 1})


def class_table(num_classes: int, class_colors: Sequence[Sequence[int]] | None) -> np.ndarray:
    """[C + 1, 3] uint8 class colours (the export palette; last row the unlabelled grey)."""
    from sgtool.export.common import class_color_table

    return class_color_table(num_classes, class_colors)


def scene_from_arrays(
    centres: np.ndarray,  # [N, 3]
    radii: np.ndarray,  # [N]
    rgb: np.ndarray,  # [N, 3]
    opacity: np.ndarray,  # [N]
    labels: np.ndarray | None = None,  # [N]
    class_names: Sequence[str] | None = None,
    class_colors: Sequence[Sequence[int]] | None = None,
    trajectories: Sequence[Trajectory] = (),
    objects: Sequence[ObjectBox] = (),
    aspect: float = 4.0 / 3.0,
    fov_y: float = 1.0,
) -> MapScene:
    """A :class:`MapScene` from arrays (checks the shapes once)."""
    centres = np.asarray(centres, dtype=np.float32).reshape(-1, 3)
    n = len(centres)
    radii = np.asarray(radii, dtype=np.float32).reshape(n)
    rgb = np.asarray(rgb, dtype=np.float32).reshape(n, 3)
    opacity = np.clip(np.asarray(opacity, dtype=np.float32).reshape(n), 0.0, 1.0)
    names = list(class_names or [])
    if labels is not None:
        labels = np.asarray(labels, dtype=np.int64).reshape(n)
        top = int(labels.max()) + 1 if n else 0
        names += [f"class_{i}" for i in range(len(names), top)]
    return MapScene(
        centres=centres,
        radii=radii,
        rgb=rgb,
        opacity=opacity,
        labels=labels,
        class_names=names,
        class_colors=class_table(len(names), class_colors),
        trajectories=list(trajectories),
        objects=list(objects),
        aspect=float(aspect),
        fov_y=float(fov_y),
    )


def camera_shape(camera) -> tuple[float, float]:
    """(aspect = width / height, vertical fov in radians) of a :class:`Camera`."""
    return camera.width / camera.height, float(2.0 * np.arctan(camera.height / (2.0 * camera.fy)))


def scene_from_run(run, objects_path: Path | None = None) -> MapScene:
    """The scene of a loaded :class:`~sgtool.run_folder.Run`: its map, class colours, the
    estimated trajectory (with keyframes), ``trajectory_gt.txt`` in the map's frame when
    present, the boxes of ``objects_path`` (default: RUN/objects.json when present) and the
    loop edges of RUN/posegraph.json when present."""
    from sgtool.run_folder import read_tum_trajectory
    from sgtool.viewer.objects import find_objects, load_objects
    from sgtool.viewer.posegraph import POSEGRAPH, load_loop_edges

    gmap = run.map
    trajs = [Trajectory("estimated", run.c2w, list(run.keyframes), EST_COLOR)]
    gt_path = Path(run.path) / "trajectory_gt.txt"
    if gt_path.is_file():
        _, gt = read_tum_trajectory(gt_path)
        trajs.append(Trajectory("ground truth", gt_in_map_frame(run.c2w, gt), [], GT_COLOR))
    objects_path = objects_path or find_objects(run.path)
    objects = load_objects(objects_path) if objects_path is not None else []
    aspect, fov_y = camera_shape(run.camera)
    graph_path = Path(run.path) / POSEGRAPH
    loops = (
        load_loop_edges(graph_path, run.c2w, list(run.keyframes)) if graph_path.is_file() else None
    )
    scene = scene_from_arrays(
        gmap.means.detach().cpu().numpy(),
        gmap.radii.detach().cpu().numpy(),
        gmap.rgb.detach().cpu().numpy(),
        gmap.opacity.detach().cpu().numpy(),
        run.labels_of_gaussians(),
        run.class_names,
        run.class_colors,
        trajs,
        objects,
        aspect,
        fov_y,
    )
    if loops is not None:
        scene.loop_edges = loops.segments
    return scene
