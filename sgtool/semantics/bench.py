"""Forward time of the 2D segmenters per frame (``sgtool bench seg``)."""

from __future__ import annotations

import statistics
import time

import torch

from sgtool.semantics.models.heads import build_model


def bench_segmenter(
    arch: str,
    width: int,
    height: int,
    *,
    backbone: str = "vits14",
    input_height: int = 224,
    num_classes: int = 13,
    repeats: int = 3,
    threads: int | None = None,
) -> dict:
    """Median seconds of one no-grad forward on a random [1, 3, H, W] frame (random weights:
    the time does not depend on them). One warm-up run first; torch's thread count is
    restored afterwards."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _bench(arch, width, height, backbone, input_height, num_classes, repeats)
    finally:
        torch.set_num_threads(before)


def _bench(arch, width, height, backbone, input_height, num_classes, repeats) -> dict:
    torch.manual_seed(0)
    config = {"size": backbone, "input_height": input_height} if arch == "dinov2-head" else None
    model = build_model(arch, num_classes, config).eval()
    rgb = torch.rand(1, 3, height, width)
    depth = torch.rand(1, 1, height, width) * 3
    times = []
    with torch.no_grad():
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            model(rgb, depth)
            if i:
                times.append(time.perf_counter() - t0)
    row = {
        "arch": arch,
        "frame": [width, height],
        "threads": torch.get_num_threads(),
        "seconds": statistics.median(times),
        "repeats": repeats,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    if arch == "dinov2-head":
        h = max(14, round(input_height / 14) * 14)
        w = max(14, round(input_height * width / height / 14) * 14)
        row.update(backbone=backbone, input=[w, h])
    return row
