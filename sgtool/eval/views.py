"""Render a run's map at a pose, and the frames of its sequence at the SLAM resolution.

Used by ``sgtool eval`` (metrics) and ``sgtool render`` (images). SLAM and eval both open the
sequence through the data layer at the run's ``downscale`` / ``crop`` (:mod:`sgtool.data.base`)
and turn frames into tensors with :func:`sgtool.data.slam_frame.prepare_frame`, so ground truth
and renders line up pixel for pixel.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sgtool.config import DataConfig, SlamConfig
from sgtool.errors import DataError, RunFolderError
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render.renderer import Renderer
from sgtool.run_folder import Run

log = logging.getLogger(__name__)


@dataclass
class View:
    """A rendered view at the run camera's resolution H x W (numpy, CPU).

    Attributes:
        rgb: [H, W, 3] float32 clamped to [0, 1].
        depth: [H, W] float32 metres (the renderer's un-normalised depth, sum d_i w_i).
        silhouette: [H, W] float32 accumulated opacity.
        labels: [H, W] int64 argmax of the classifier on the rendered features, or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    silhouette: np.ndarray
    labels: np.ndarray | None


def run_renderer(run: Run, backend: str = "auto", device: torch.device | str = "cpu") -> Renderer:
    """The :class:`~sgtool.render.renderer.Renderer` for ``run``'s map: ``backend`` on
    ``device`` with the run's near plane (``render.near`` of its config, else 0.01 m)."""
    from sgtool.render.renderer import DEFAULT_NEAR_M

    near = float(run.config.get("render", {}).get("near", DEFAULT_NEAR_M))
    return Renderer.resolve(backend, device, near)


@torch.no_grad()
def render_view(
    run: Run,
    c2w: np.ndarray,  # [4, 4] camera-to-world in the run's (estimated) world frame
    *,
    camera: Camera | None = None,
    renderer: Renderer | None = None,
    backend: str = "auto",
    device: torch.device | str = "cpu",
    _cache: dict | None = None,
) -> View:
    """Render ``run.map`` (colour, depth, silhouette, classifier labels) at ``c2w``.

    ``renderer`` (resolve it once for many views: :func:`run_renderer`); without it
    ``run_renderer(run, backend, device)`` is used."""
    from sgtool.geometry.se3 import c2w_to_w2c

    renderer = renderer or run_renderer(run, backend, device)
    device = renderer.device
    camera = camera or run.camera
    key = ("inputs", str(device))
    if _cache is not None and key in _cache:
        g, clf = _cache[key]
    else:
        g = GaussianMap({k: v.detach().float() for k, v in run.map.to(device).params.items()})
        clf = run.classifier.to(device) if run.classifier is not None else None
        if _cache is not None:
            _cache[key] = (g, clf)
    w2c = c2w_to_w2c(torch.as_tensor(np.asarray(c2w), dtype=torch.float64)).float().to(device)
    out = renderer.render_map(g, camera, w2c, features=clf is not None)
    labels = None
    if clf is not None:
        labels = clf(out.features.float()).argmax(-1).cpu().numpy().astype(np.int64)
    return View(
        rgb=out.rgb.clamp(0, 1).float().cpu().numpy(),
        depth=out.depth.float().cpu().numpy(),
        silhouette=out.silhouette.float().cpu().numpy(),
        labels=labels,
    )


def data_config(run: Run) -> DataConfig:
    """The run's DataConfig (from its resolved config, else the checkpoint's sequence dict)."""
    if run.config:
        try:
            return SlamConfig.from_dict(run.config, source=str(run.path / "checkpoint.pt")).data
        except Exception as exc:  # noqa: BLE001 - fall back to the sequence record below
            log.debug("config in checkpoint not parsed (%s); using the sequence record", exc)
    s = run.sequence
    return DataConfig(
        downscale=float(s.get("downscale", 1.0)),
        crop=int(s.get("crop", 0)),
        start=int(s.get("start", 0)),
        stride=int(s.get("stride", 1)),
    )


def open_run_sequence(run: Run, seq: str | Path | None = None, fmt: str | None = None):
    """Open the sequence a run was made from (or ``seq``), checked against the run's camera.

    Returns:
        (sequence, data_config, source_indices): the sequence at the SLAM resolution (every
        raw frame, no start/stride) and ``source_indices[i]``, its frame of the run's processed
        frame i.
    """
    from sgtool.data import open_sequence, reader_options

    recorded = run.sequence.get("path")
    path = Path(seq) if seq is not None else (Path(recorded) if recorded else None)
    if path is None:
        raise RunFolderError(
            f"{run.path / 'checkpoint.pt'} records no sequence path; pass the dataset with --seq"
        )
    if not path.exists():
        raise DataError(
            f"{path}: sequence folder not found; pass the dataset the run used with --seq"
        )
    fmt = fmt or run.sequence.get("format") or None
    dc = data_config(run)
    # all raw frames at the SLAM resolution: the run's source_indices select among them
    sequence = open_sequence(
        path, format=fmt, downscale=dc.downscale, crop=dc.crop, **reader_options(dc)
    )
    cam = sequence.camera
    if not cameras_match(cam, run.camera):
        raise DataError(
            f"{path}: its camera at the SLAM resolution ({_cam_str(cam)}) differs from the run's "
            f"({_cam_str(run.camera)}); pass the sequence the run was made from with --seq"
        )
    src = run.sequence.get("source_indices")
    n = len(run.c2w)
    if src is None:
        src = list(range(dc.start, len(sequence), dc.stride))[:n]
    src = [int(i) for i in src][:n]
    if len(src) < n or (src and max(src) >= len(sequence)):
        raise DataError(
            f"{path}: has {len(sequence)} frames, fewer than the run's {n}; "
            "pass the sequence the run was made from with --seq"
        )
    return sequence, dc, src


def cameras_match(a: Camera, b: Camera, tol: float = 1e-3) -> bool:
    return (a.width, a.height) == (b.width, b.height) and all(
        abs(x - y) <= tol for x, y in ((a.fx, b.fx), (a.fy, b.fy), (a.cx, b.cx), (a.cy, b.cy))
    )


def _cam_str(c: Camera) -> str:
    return f"{c.width}x{c.height}, fx {c.fx:.2f}, fy {c.fy:.2f}, cx {c.cx:.2f}, cy {c.cy:.2f}"


def load_frame(sequence, index: int, dc: DataConfig):
    """Frame ``index`` of a sequence opened at the SLAM resolution (:func:`open_run_sequence`)
    as a :class:`~sgtool.data.slam_frame.SlamFrame` on the CPU, with the run's depth cut."""
    from sgtool.data.slam_frame import prepare_frame

    return prepare_frame(sequence[index], index, torch.device("cpu"), dc.depth_max_m)


def class_palette(run: Run, num_classes: int | None = None) -> np.ndarray:
    """[C, 3] uint8 class colours: the run's own, else the PASCAL VOC bit-pattern palette."""
    n = num_classes
    if n is None:
        n = (
            len(run.class_names)
            if run.class_names
            else (run.classifier.out_features if run.classifier is not None else 0)
        )
    if run.class_colors and len(run.class_colors) >= n:
        return np.asarray(run.class_colors[:n], dtype=np.uint8).reshape(-1, 3)
    return voc_palette(n)


def voc_palette(n: int) -> np.ndarray:
    """[n, 3] uint8 distinct colours (the PASCAL VOC label colour map)."""
    out = np.zeros((n, 3), dtype=np.uint8)
    for i in range(n):
        c, r, g, b = i + 1, 0, 0, 0
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        out[i] = (r, g, b)
    return out


def colorize_labels(labels: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """[H, W] int labels -> [H, W, 3] uint8; ignored / out-of-range ids are black."""
    out = np.zeros(labels.shape + (3,), dtype=np.uint8)
    ok = (labels >= 0) & (labels < len(palette))
    out[ok] = palette[labels[ok]]
    return out
