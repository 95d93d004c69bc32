"""Which ``--label-noise P`` gives which input mIoU, without writing a scene per P.

The fusion benchmark (docs/results.md, issue 15) wants ``miou_2d_input`` in a band (70-85 %).
The noise of :mod:`sgtool.synth.label_noise` is seeded per scene seed and frame, so the labels
``sgtool synth --seed S --label-noise P`` would write follow from the exact labels of any scene
of seed ``S`` (with or without noise: ``clean_labels/`` is used when present). This module
replays that noise and scores it as ``sgtool slam`` scores ``miou_2d_input``: at the SLAM
resolution (``downscale``, pixel-centre nearest for labels), on every ``every``-th frame, void
where the depth is 0::

    python -m sgtool.synth.noise_strength SCENE 0.3 0.4 0.5
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from sgtool.data import open_sequence
from sgtool.data.resize import nearest_resize
from sgtool.errors import DataError
from sgtool.metrics.semantic import ConfusionMatrix
from sgtool.synth.label_noise import noisy_labels
from sgtool.synth.scene import CLASSES, LABEL_IGNORE_VALUE
from sgtool.synth.writer import LABEL_NOISE_STREAM, STRUCTURE_IDS


def _exact_labels(scene: Path, i: int) -> np.ndarray:
    """Full-size exact labels [H, W] int64 (-1 = void) of frame ``i``."""
    folder = scene / "clean_labels" if (scene / "clean_labels").is_dir() else scene / "results"
    path = folder / f"label{i:06d}.png"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: missing or unreadable; give a scene written by sgtool synth")
    lab = img.astype(np.int64)
    lab[img == LABEL_IGNORE_VALUE] = -1
    return lab


def input_mious(
    scene: str | Path, strengths: Iterable[float], downscale: float = 0.5, every: int = 5
) -> dict[float, float]:
    """``{P: miou_2d_input in percent}`` that ``--label-noise P`` gives for the scene's seed.

    Args:
        scene: a folder written by ``sgtool synth`` (its ``synth.json`` gives the seed).
        strengths: label-noise strengths P in [0, 1].
        downscale: the SLAM resolution factor (the ``synthetic`` recipe: 0.5).
        every: score every k-th frame (``eval.every``, 5 by default).
    """
    scene = Path(scene)
    meta = scene / "synth.json"
    if not meta.is_file():
        raise DataError(f"{meta}: missing; give a scene folder written by sgtool synth")
    seed = int(json.loads(meta.read_text())["seed"])
    seq = open_sequence(scene, downscale=downscale)
    frames = range(0, len(seq), every)
    valid = {i: seq[i].depth_m > 0 for i in frames}
    exact = {i: _exact_labels(scene, i) for i in frames}
    out: dict[float, float] = {}
    for p in strengths:
        cm = ConfusionMatrix(len(CLASSES))
        for i in frames:
            rng = np.random.default_rng([seed, LABEL_NOISE_STREAM, i])
            noisy = noisy_labels(exact[i], float(p), rng, len(CLASSES), STRUCTURE_IDS)
            h, w = valid[i].shape
            truth = np.where(valid[i], nearest_resize(exact[i], w, h), -1)
            cm.update(np.clip(nearest_resize(noisy, w, h), 0, None), truth)
        out[float(p)] = cm.miou()
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("usage: python -m sgtool.synth.noise_strength SCENE P [P ...]", file=sys.stderr)
        return 2
    for p, miou in input_mious(argv[0], [float(x) for x in argv[1:]]).items():
        print(f"{argv[0]}  P={p:g}  miou_2d_input {miou:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
