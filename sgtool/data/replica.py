"""Replica in the NICE-SLAM / SplaTAM layout (also what ``sgtool synth`` writes).

Layout (docs/formats/replica.md)::

    SCENE/results/frame%06d.jpg     colour
    SCENE/results/depth%06d.png     uint16 depth, metres = value / 6553.5 (scale in cam_params)
    SCENE/results/label%06d.png     optional uint8/uint16 class ids (synthetic scenes)
    SCENE/clean_labels/label%06d.png  optional exact labels when results/ holds noisy ones
                                    (``sgtool synth --label-noise``); evaluation scores these
    SCENE/traj.txt                  one row-major 4x4 camera-to-world per line (>= frames)
    cam_params.json                 in SCENE or a folder above it; else standard Replica values
    classes.json                    optional, in SCENE or its parent: class names and colours
    mesh.ply | ../SCENE_mesh.ply    optional ground-truth mesh
"""

from __future__ import annotations

import re
from pathlib import Path

from sgtool.data.base import FileSequence, check_counts, numbered_entries
from sgtool.data.io import read_classes, read_json, read_matrix_lines
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "replica"
DEPTH_SCALE = 6553.5
#: Replica as rendered for NICE-SLAM: 1200x680, fx = fy = 600, cx 599.5, cy 339.5.
DEFAULT_CAMERA = Camera(width=1200, height=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5)
#: stored label value meaning "no class" unless classes.json says otherwise.
DEFAULT_LABEL_IGNORE = (255, 65535)

_FRAME_RE = re.compile(r"frame(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)
_DEPTH_RE = re.compile(r"depth(\d+)\.png$", re.IGNORECASE)
_LABEL_RE = re.compile(r"label(\d+)\.png$", re.IGNORECASE)


def scene_folder(path: Path) -> Path | None:
    """The folder holding ``results/``: ``path`` itself or its single subfolder that has it."""
    path = Path(path)
    if (path / "results").is_dir():
        return path
    if path.is_dir():
        subs = sorted(p for p in path.iterdir() if p.is_dir() and (p / "results").is_dir())
        if len(subs) == 1:
            return subs[0]
    return None


def is_replica(path: Path) -> bool:
    scene = scene_folder(path)
    return scene is not None and any(_DEPTH_RE.match(p.name) for p in (scene / "results").iterdir())


def _find_up(scene: Path, name: str, levels: int = 2) -> Path | None:
    p = scene
    for _ in range(levels + 1):
        if (p / name).is_file():
            return p / name
        p = p.parent
    return None


def read_cam_params(path: Path) -> tuple[Camera, float]:
    """Read a NICE-SLAM ``cam_params.json`` -> (Camera, depth scale)."""
    d = read_json(path, "camera file")
    c = d.get("camera", d)
    try:
        cam = Camera(
            width=int(c["w"]),
            height=int(c["h"]),
            fx=float(c["fx"]),
            fy=float(c["fy"]),
            cx=float(c["cx"]),
            cy=float(c["cy"]),
        )
        scale = float(c.get("scale", DEPTH_SCALE))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(
            f"camera file {path} lacks {exc}; expected keys camera.w, h, fx, fy, cx, cy, scale"
        ) from None
    return cam, scale


def _indexed(folder: Path, regex: re.Pattern) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        m = regex.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


def find_mesh(scene: Path) -> Path | None:
    for cand in (
        scene / "mesh.ply",
        scene.parent / f"{scene.name}_mesh.ply",
        scene.parent / f"{scene.name}.ply",
    ):
        if cand.is_file():
            return cand
    return None


class ReplicaSequence(FileSequence):
    format_name = FORMAT


def open_replica(path: Path, **options) -> ReplicaSequence:
    """Open a Replica (NICE-SLAM layout) scene; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    scene = scene_folder(path)
    if scene is None:
        raise DataError(f"{path} has no results/ folder; expected the Replica NICE-SLAM layout")
    results = scene / "results"
    rgbs = _indexed(results, _FRAME_RE)
    depths = _indexed(results, _DEPTH_RE)
    labels = _indexed(results, _LABEL_RE)
    check_counts(results, len(rgbs), len(depths))
    if sorted(rgbs) != sorted(depths):
        missing = sorted(set(rgbs) ^ set(depths))[:3]
        raise DataError(
            f"{results} colour and depth frame numbers differ (e.g. {missing}); "
            "every frameNNNNNN.jpg needs its depthNNNNNN.png"
        )
    warnings = []
    cam_file = _find_up(scene, "cam_params.json")
    if cam_file is not None:
        camera, scale = read_cam_params(cam_file)
    else:
        camera, scale = DEFAULT_CAMERA, DEPTH_SCALE
        warnings.append("no cam_params.json found; using the standard Replica intrinsics")
    traj_file = scene / "traj.txt"
    poses = read_matrix_lines(traj_file) if traj_file.is_file() else []
    if not traj_file.is_file():
        warnings.append(f"no {traj_file.name}; the sequence has no ground-truth poses")
    ids = sorted(rgbs)
    if ids[-1] - ids[0] + 1 != len(ids):
        n_gap = ids[-1] - ids[0] + 1 - len(ids)
        warnings.append(f"frame numbers {ids[0]}..{ids[-1]} in {results} skip {n_gap} frames")
    if poses and len(poses) < ids[-1] + 1:
        warnings.append(
            f"{traj_file} has {len(poses)} poses for frames up to {ids[-1]}; later frames have none"
        )
    label_ignore: tuple[int, ...] = DEFAULT_LABEL_IGNORE
    classes = None
    classes_file = _find_up(scene, "classes.json", levels=1)
    if classes_file is not None:
        classes, ignore = read_classes(classes_file)
        label_ignore = ignore or DEFAULT_LABEL_IGNORE
    if labels and set(labels) != set(ids):
        warnings.append(f"{results} has label images for {len(labels)} of {len(ids)} frames")
    clean = scene / "clean_labels"  # sgtool synth --label-noise: the exact labels, for eval
    eval_labels = _indexed(clean, _LABEL_RE) if clean.is_dir() else {}
    if eval_labels and set(eval_labels) != set(labels):
        warnings.append(
            f"{clean} has {len(eval_labels)} label images for {len(labels)} in results/"
        )
    entries = numbered_entries(ids, rgbs, depths, poses, labels, eval_labels=eval_labels)
    seq = ReplicaSequence(
        scene, camera, entries, scale, label_ignore=label_ignore, name=scene.name, **options
    )
    seq.classes = classes
    seq.mesh_path = find_mesh(scene)
    seq.warnings = warnings + seq.warnings
    return seq
