"""Densification on a revisit: mapping views the map has already seen adds (almost) nothing.

The box room is mapped along frames 0..5 at their true poses (densify, optimise on a window,
prune: the pipeline's mapping step), then the same views are visited again in reverse order:
the map must not grow by more than a few Gaussians per view, while the first pass added
hundreds (the new parts of the room).
"""

from __future__ import annotations

import numpy as np
import torch

from sgtool.config import DensifyConfig, MappingConfig, PruneConfig
from sgtool.geometry.se3 import c2w_to_w2c
from sgtool.map.init import gaussians_from_frame
from sgtool.render import Renderer, available_backends
from sgtool.slam.keyframes import Keyframe
from sgtool.slam.mapper import Mapper
from tests.slam.box_scene import BoxSequence, box_pose

BACKEND = "native" if "native" in available_backends() else "reference"


def _view(seq: BoxSequence, i: int) -> Keyframe:
    fr = seq.load(i)
    labels = torch.from_numpy(fr.labels)
    feat = torch.nn.functional.one_hot(labels, 6).float()
    c2w = torch.from_numpy(box_pose(i, seq.step_m)).float()
    depth = torch.from_numpy(fr.depth_m).float()
    return Keyframe(i, c2w, torch.from_numpy(fr.rgb), depth, labels, feat)


def _map_step(gmap, view, window, mapper, densify, prune, renderer, cam, rng) -> int:
    with torch.no_grad():
        out = renderer.render_map(gmap, cam, c2w_to_w2c(view.c2w), features=False)
    added = densify.step_pre_mapping(
        gmap, out.silhouette, out.depth, view.rgb, view.depth, view.feature_target, cam,
        view.c2w,
    )  # fmt: skip
    mapper.optimize(gmap, None, view, window, 8, rng)
    prune.step_post_mapping(gmap, 1.5)
    return added


def test_revisiting_mapped_views_adds_almost_nothing():
    seq = BoxSequence(n=40, width=32, height=24, step_m=0.05)  # 5 cm and 0.3 deg per frame
    cam = seq.camera
    renderer = Renderer.resolve(BACKEND)
    dc = DensifyConfig()
    densify, prune = dc.strategy(), PruneConfig().strategy()
    mapper = Mapper(MappingConfig(lr_means=0.0005), cam, renderer)
    rng = np.random.default_rng(0)
    first = _view(seq, 0)
    gmap = gaussians_from_frame(
        first.rgb, first.depth, first.feature_target, cam, first.c2w,
        opacity=dc.init_opacity, radius_factor=dc.radius_factor,
    )  # fmt: skip
    mapper.optimize(gmap, None, first, [], 30, rng, lr_means=0.002)
    keyframes = [first]
    forward = []
    for i in range(3, 31, 3):  # the camera moves 15 cm per step: new wall parts at the border
        v = _view(seq, i)
        forward.append(_map_step(gmap, v, keyframes[-2:], mapper, densify, prune, renderer,
                                 cam, rng))  # fmt: skip
        keyframes.append(v)
    n_mapped = len(gmap)
    again = [
        _map_step(gmap, v, keyframes[-2:], mapper, densify, prune, renderer, cam, rng)
        for v in reversed(keyframes)
    ]
    pixels = cam.width * cam.height
    assert sum(forward) > 0.3 * pixels  # the first pass does find new surface
    assert max(again) <= 0.01 * pixels, again  # a revisit adds at most 1 % of a view
    assert len(gmap) <= n_mapped + 0.02 * pixels
