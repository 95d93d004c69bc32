"""Write a synthetic scene in the Replica NICE-SLAM layout (read by sgtool.data.replica).

Output folder::

    OUT/results/frame%06d.jpg   colour, JPEG quality 95
    OUT/results/depth%06d.png   uint16, metres = value / 6553.5
    OUT/results/label%06d.png   uint8 class ids (classes.json), 255 = no class; with
                                --label-noise P: labels as a 2D segmenter would make them
    OUT/clean_labels/label%06d.png  with --label-noise: the exact labels (what eval scores)
    OUT/traj.txt                one row-major 4x4 camera-to-world per line
    OUT/cam_params.json         {"camera": {w, h, fx, fy, cx, cy, scale}}
    OUT/classes.json            class ids, names, display colours, ignore value
    OUT/mesh.ply                binary ground-truth mesh, per-vertex colour and label
    OUT/objects.json            ground-truth object instances and boxes (docs/objects.md)
    OUT/synth.json              the generator settings (seed, frames, ...)
    OUT/novel/...               with --novel N: N held-out views in the same layout (no mesh),
                                placed by --novel-placement (near: between path poses)
"""

from __future__ import annotations

import errno
import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from sgtool.errors import ConfigError, OutputError, os_error_message
from sgtool.files import make_dirs, replace_dir_atomic, temp_dir
from sgtool.geometry.camera import Camera
from sgtool.synth.appearance import APPEARANCES, vary_appearance
from sgtool.synth.coverage import PathCoverage
from sgtool.synth.label_noise import noisy_labels
from sgtool.synth.objects import objects_json
from sgtool.synth.render import RoomRenderer
from sgtool.synth.scene import CLASSES, LABEL_IGNORE_VALUE, Room, build_room
from sgtool.synth.trajectory import (
    NOVEL_PLACEMENTS,
    lap_trajectory,
    novel_views,
    orbit_trajectory,
)

log = logging.getLogger(__name__)

DEPTH_SCALE = 6553.5
JPEG_QUALITY = 95
#: random stream of the label noise (0: path depth noise, 1: novel-view depth noise)
LABEL_NOISE_STREAM = 2
STRUCTURE_IDS = tuple(
    i for i, (name, _) in enumerate(CLASSES) if name in ("floor", "wall", "ceiling")
)


@dataclass
class SynthConfig:
    frames: int = 100  # frames on the camera path
    width: int = 320  # image width, pixels
    height: int = 240  # image height, pixels
    seed: int = 0  # scene layout, textures, trajectory and noise
    depth_noise: float = 0.0  # std of Gaussian depth noise in metres (0 = off)
    novel: int = 0  # extra held-out views written to OUT/novel/
    novel_placement: str = "near"  # near (between path poses) | far (0.15-0.3 m off the path)
    label_noise: float = 0.0  # strength of segmenter-like label errors in [0, 1] (0 = exact)
    appearance: str = "class"  # class (albedo per class) | varied (per instance, shared palette)
    speed: float = 1.0  # per-frame motion multiplier along the path (1 = the default path)
    shake: float = 0.0  # hand-held jitter amplitude, metres (0 = off)
    laps: int = 1  # > 1: the path is one closed loop driven this many times (revisits)
    kidnap: tuple[int, int] | None = None  # frames [start, end) replaced (a tracking gap)
    kidnap_mode: str = "zero"  # zero (depth 0 there) | other (seed + 1's scene and path)

    def check(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"--frames must be >= 1; got {self.frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ConfigError(f"--width/--height must be 16..4096; got {self.width}x{self.height}")
        if self.depth_noise < 0:
            raise ConfigError(f"--depth-noise must be >= 0 metres; got {self.depth_noise}")
        if self.novel < 0:
            raise ConfigError(f"--novel must be >= 0; got {self.novel}")
        if self.novel_placement not in NOVEL_PLACEMENTS:
            raise ConfigError(
                f"unknown --novel-placement {self.novel_placement!r}; "
                f"use {' or '.join(NOVEL_PLACEMENTS)}"
            )
        if self.appearance not in APPEARANCES:
            raise ConfigError(
                f"unknown --appearance {self.appearance!r}; use {' or '.join(APPEARANCES)}"
            )
        if not 0.0 <= self.label_noise <= 1.0:
            raise ConfigError(f"--label-noise must be in [0, 1]; got {self.label_noise}")
        if not 0 < self.speed <= 20:
            raise ConfigError(f"--speed must be in (0, 20]; got {self.speed}")
        if not 0 <= self.shake <= 0.2:
            raise ConfigError(f"--shake must be 0..0.2 metres; got {self.shake}")
        if not 1 <= self.laps <= 100:
            raise ConfigError(f"--laps must be 1..100; got {self.laps}")
        if self.laps > 1 and self.frames < 20 * self.laps:
            raise ConfigError(
                f"--laps {self.laps} needs at least {20 * self.laps} frames (20 a lap); "
                f"got --frames {self.frames}"
            )
        if self.laps > 1 and self.speed != 1.0:
            raise ConfigError(
                "--speed does not apply with --laps > 1 (a lap is --frames / --laps frames "
                "long); set the motion per frame with --frames instead"
            )
        if self.kidnap_mode not in KIDNAP_MODES:
            raise ConfigError(
                f"unknown --kidnap-mode {self.kidnap_mode!r}; use {' or '.join(KIDNAP_MODES)}"
            )
        if self.kidnap is not None:
            a, b = self.kidnap
            if not 0 < a < b <= self.frames:
                raise ConfigError(
                    f"--kidnap {a}:{b} must be START:END with 0 < START < END <= --frames "
                    f"({self.frames}); frames START..END-1 are replaced"
                )

    def settings(self) -> dict:
        """What ``synth.json`` records: every field, less laps / kidnap at their defaults
        (so scenes written before those options existed keep their bytes)."""
        out = asdict(self)
        if self.laps == 1:
            del out["laps"]
        if self.kidnap is None:
            del out["kidnap"], out["kidnap_mode"]
        else:
            out["kidnap"] = list(self.kidnap)
            if self.kidnap_mode == "other":
                out["kidnap_seed"] = self.seed + 1
        return out

    def is_kidnapped(self, i: int) -> bool:
        """Whether path frame ``i`` is one that ``kidnap`` replaces."""
        return self.kidnap is not None and self.kidnap[0] <= i < self.kidnap[1]

    def path(self, room_size: np.ndarray, seed: int | None = None) -> np.ndarray:
        """[frames, 4, 4] c2w of the camera path (of this or another ``seed``'s room)."""
        seed = self.seed if seed is None else seed
        if self.laps > 1:
            return lap_trajectory(room_size, self.frames, self.laps, seed, self.shake)
        return orbit_trajectory(room_size, self.frames, seed, self.speed, self.shake)


#: what ``SynthConfig.kidnap`` puts in the replaced frames (``sgtool synth --kidnap-mode``)
KIDNAP_MODES = ("zero", "other")


def parse_frame_range(text: str) -> tuple[int, int]:
    """``"100:120"`` -> (100, 120): frames 100..119 (the ``--kidnap`` syntax)."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise ConfigError(
            f"--kidnap must be START:END (frames START..END-1, e.g. 100:120); got {text!r}"
        ) from None


def synth_camera(width: int, height: int) -> Camera:
    """Intrinsics of synthetic views: fx = fy = 0.6 * width (an 80 degree horizontal view)."""
    f = 0.6 * width
    return Camera(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2)


def write_ply(
    path: Path, vertices: np.ndarray, colors: np.ndarray, labels: np.ndarray, triangles: np.ndarray
) -> None:
    """Binary little-endian PLY: x y z (float32), red green blue (uchar), label (int32) per
    vertex; vertex_indices (uchar count, int32) per face."""
    vdt = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("label", "<i4"),
        ]
    )
    v = np.empty(len(vertices), dtype=vdt)
    v["x"], v["y"], v["z"] = vertices.T.astype(np.float32)
    c = np.clip(np.round(colors * 255), 0, 255).astype(np.uint8)
    v["red"], v["green"], v["blue"] = c.T
    v["label"] = labels
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    f = np.empty(len(triangles), dtype=fdt)
    f["n"] = 3
    f["i"] = triangles
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment sgtool synthetic room\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int label\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    path.write_bytes(header.encode("ascii") + v.tobytes() + f.tobytes())


def _imwrite(path: Path, img: np.ndarray, params: list[int] | None = None) -> None:
    """cv2.imwrite that fails loudly (it returns False on a full disk instead of raising)."""
    if not cv2.imwrite(str(path), img, params or []):
        raise OSError(errno.EIO, "could not write the image (disk full?)", str(path))


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def _write_views(
    folder: Path,
    renderer: RoomRenderer,
    camera: Camera,
    poses: np.ndarray,
    cfg: SynthConfig,
    noise_stream: int,
    progress: Callable[[int, int], None] | None,
    kidnapped: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> None:
    results = folder / "results"
    results.mkdir(parents=True)
    lines = []
    for i, c2w in enumerate(poses):
        if kidnapped is not None and cfg.is_kidnapped(i):
            rgb, depth, labels = kidnapped(i)
        else:
            rgb, depth, labels = renderer.render(camera, c2w)
        if cfg.depth_noise > 0:
            rng = np.random.default_rng([cfg.seed, noise_stream, i])
            noisy = depth + rng.normal(0.0, cfg.depth_noise, size=depth.shape).astype(np.float32)
            depth = np.where(depth > 0, np.maximum(noisy, 0.0), 0.0)
        bgr = cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        _imwrite(results / f"frame{i:06d}.jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        d16 = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        _imwrite(results / f"depth{i:06d}.png", d16)
        lab = np.where(labels < 0, LABEL_IGNORE_VALUE, labels).astype(np.uint8)
        if cfg.label_noise > 0 and noise_stream == 0:  # novel views stay exact (eval only)
            make_dirs(folder / "clean_labels")
            _imwrite(folder / "clean_labels" / f"label{i:06d}.png", lab)
            rng = np.random.default_rng([cfg.seed, LABEL_NOISE_STREAM, i])
            noisy = noisy_labels(labels, cfg.label_noise, rng, len(CLASSES), STRUCTURE_IDS)
            lab = np.where(noisy < 0, LABEL_IGNORE_VALUE, noisy).astype(np.uint8)
        _imwrite(results / f"label{i:06d}.png", lab)
        lines.append(" ".join(f"{x:.18e}" for x in c2w.ravel()))
        if progress is not None:
            progress(i + 1, len(poses))
    (folder / "traj.txt").write_text("\n".join(lines) + "\n")
    _write_json(
        folder / "cam_params.json",
        {
            "camera": {
                "w": camera.width,
                "h": camera.height,
                "fx": camera.fx,
                "fy": camera.fy,
                "cx": camera.cx,
                "cy": camera.cy,
                "scale": DEPTH_SCALE,
            }
        },
    )
    _write_json(
        folder / "classes.json",
        {
            "classes": [
                {"id": i, "name": name, "color": list(color)}
                for i, (name, color) in enumerate(CLASSES)
            ],
            "ignore_value": LABEL_IGNORE_VALUE,
        },
    )


def write_scene(
    out: str | Path,
    cfg: SynthConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render and write a synthetic semantic scene to ``out`` (atomically: a temporary sibling
    folder renamed at the end, so a failed run leaves nothing half-written).

    Same ``cfg`` -> byte-identical files. Returns the output folder.
    """
    cfg = cfg or SynthConfig()
    cfg.check()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} is a file, not a folder; pick another output folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(
            f"{out} already exists and is not empty; pass --overwrite or pick another"
        )
    make_dirs(out.parent)
    room = build_room(cfg.seed)
    if cfg.appearance == "varied":
        vary_appearance(room, cfg.seed)
    renderer = RoomRenderer(room)
    camera = synth_camera(cfg.width, cfg.height)
    poses = cfg.path(room.size)
    kidnapped = _kidnap_views(renderer, camera, poses, cfg) if cfg.kidnap else None
    tmp = temp_dir(out.parent, prefix=f".{out.name}.")
    try:
        _write_views(tmp, renderer, camera, poses, cfg, 0, progress, kidnapped)
        write_ply(
            tmp / "mesh.ply",
            room.vertices,
            room.vertex_colors(),
            room.vertex_labels,
            room.triangles,
        )
        _write_json(tmp / "objects.json", objects_json(room))
        if cfg.novel:
            _write_views(
                tmp / "novel",
                renderer,
                camera,
                _novel_poses(renderer, camera, poses, room, cfg),
                cfg,
                1,
                None,
            )
        _write_json(tmp / "synth.json", {"generator": "sgtool synth", **cfg.settings()})
        replace_dir_atomic(tmp, out)  # an old OUT is removed only once the new one is in place
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(os_error_message(exc, out)) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %d frames of a synthetic room to %s", cfg.frames, out)
    return out


def _kidnap_views(
    renderer: RoomRenderer, camera: Camera, poses: np.ndarray, cfg: SynthConfig
) -> Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """What a kidnapped frame ``i`` shows: ``zero``: this room at its path pose with every
    depth 0 (colour and labels kept: a depth sensor that drops out); ``other``: frame ``i``
    of seed + 1's room on its own path (what ``sgtool synth --seed S+1`` with the same
    options renders there). ``traj.txt`` keeps this room's path pose either way."""
    if cfg.kidnap_mode == "zero":

        def zero(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            rgb, depth, labels = renderer.render(camera, poses[i])
            return rgb, np.zeros_like(depth), labels

        return zero
    other = build_room(cfg.seed + 1)
    if cfg.appearance == "varied":
        vary_appearance(other, cfg.seed + 1)
    other_renderer = RoomRenderer(other)
    other_poses = cfg.path(other.size, cfg.seed + 1)
    return lambda i: other_renderer.render(camera, other_poses[i])


def _novel_poses(
    renderer: RoomRenderer, camera: Camera, poses: np.ndarray, room: Room, cfg: SynthConfig
) -> np.ndarray:
    """The held-out views: ``near`` ones redrawn until 99.5 % of what they see was seen by
    the path (:class:`~sgtool.synth.coverage.PathCoverage`)."""
    seen = None
    if cfg.novel_placement == "near":
        seen = PathCoverage(renderer, camera, poses).seen_fraction
    return novel_views(poses, room.size, cfg.novel, cfg.seed, cfg.novel_placement, seen)


def describe_room(room: Room) -> dict:
    """Small summary (for logs and `sgtool demo`)."""
    return {
        "size_m": [float(x) for x in room.size],
        "triangles": int(len(room.triangles)),
        "classes": [n for n, _ in CLASSES],
    }
