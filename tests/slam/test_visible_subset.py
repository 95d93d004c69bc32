"""Mapping on the visible subset of the map is exact: bitwise the full map's result.

A map of the box room (seen from frame 0) plus hidden Gaussians (behind the camera, beside
the image, beyond the window's views) is mapped once with ``visible_subset`` and once without,
from the same start and random stream; every parameter and the classifier must be equal bit
for bit, and the hidden Gaussians must not have moved at all.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgtool.config import MappingConfig
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame
from sgtool.map.subset import MapSubset
from sgtool.render import Renderer, available_backends
from sgtool.render.projection import visible_in_any
from sgtool.slam.keyframes import Keyframe
from sgtool.slam.mapper import Mapper
from tests.slam.box_scene import BoxSequence, box_pose

BACKENDS = [b for b in ("native", "reference") if b in available_backends()]


def _keyframe(seq: BoxSequence, i: int, yaw_deg: float = 0.0) -> Keyframe:
    fr = seq.load(i)
    c2w = box_pose(i, seq.step_m)
    if yaw_deg:
        a = np.radians(yaw_deg)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        c2w = c2w.copy()
        c2w[:3, :3] = rot @ c2w[:3, :3]
    labels = torch.from_numpy(fr.labels)
    feat = torch.nn.functional.one_hot(labels, 6).float()
    feat = torch.cat([feat, torch.zeros(*feat.shape[:2], 2)], -1)  # F = 8
    depth = torch.from_numpy(fr.depth_m).float()
    return Keyframe(i, torch.from_numpy(c2w).float(), torch.from_numpy(fr.rgb), depth, labels, feat)


def _map_with_hidden(kf: Keyframe, seq: BoxSequence) -> GaussianMap:
    g = gaussians_from_frame(kf.rgb, kf.depth, kf.feature_target, seq.camera, kf.c2w, opacity=0.9)
    n = len(g)
    gen = torch.Generator().manual_seed(3)
    # behind the camera, far beside the view, and a few on the image border (partly visible)
    c = kf.c2w[:3, 3]
    behind = c + torch.tensor([0.0, 0.0, -1.0]) + 0.3 * torch.randn(n // 2, 3, generator=gen)
    beside = c + torch.tensor([6.0, 0.0, 1.0]) + 0.3 * torch.randn(n // 2, 3, generator=gen)
    extra = torch.cat([behind, beside])
    m = extra.shape[0]
    hidden = GaussianMap.from_points(
        extra, torch.full((m,), 0.05), torch.rand(m, 3, generator=gen),
        torch.rand(m, g.num_features, generator=gen), opacity=0.8,
    )  # fmt: skip
    out = GaussianMap.empty(g.num_features)
    # interleave so the subset's rows are scattered through the map
    perm = torch.randperm(n + m, generator=gen)
    out.append(g)
    out.append(hidden)
    out.params = {k: v[perm] for k, v in out.params.items()}
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("semantic", [False, True])
def test_visible_subset_mapping_is_bitwise_the_full_maps(backend: str, semantic: bool):
    seq = BoxSequence(n=12, width=24, height=18)
    cur = _keyframe(seq, 10)
    window = [_keyframe(seq, 0), _keyframe(seq, 5, yaw_deg=40.0)]
    gmap = _map_with_hidden(window[0], seq)
    renderer = Renderer.resolve(backend)
    cfg = MappingConfig(current_frame_share=0.4, lr_means=0.002)
    results = []
    for subset in (True, False):
        g = gmap.detached()
        torch.manual_seed(0)
        clf = torch.nn.Linear(8, 6) if semantic else None
        mapper = Mapper(cfg, seq.camera, renderer, visible_subset=subset)
        mapper.optimize(g, clf, cur, window, 12, np.random.default_rng(7))
        results.append((g, clf, mapper.last_subset_size))
    (ga, ca, na), (gb, cb, nb) = results
    assert nb == -1 and 0 < na < len(gmap)  # the subset really left Gaussians out
    # bitwise by design: the subset keeps the visible Gaussians in their order, and both
    # backends composite only Gaussians whose footprint reaches a pixel (the others never
    # enter a tile list), so every render, gradient and Adam step is the same arithmetic
    for k in gmap.params:
        assert torch.equal(ga.params[k], gb.params[k]), k
        assert not ga.params[k].requires_grad
    if semantic:
        for pa, pb in zip(ca.parameters(), cb.parameters(), strict=True):
            assert torch.equal(pa, pb)
    # the Gaussians left out are bitwise where they were; the others moved
    w2cs = [torch.linalg.inv(v.c2w) for v in [cur, *window]]
    seen = visible_in_any(gmap.means, gmap.radii, seq.camera, w2cs)
    assert int(seen.sum()) == na
    assert torch.equal(ga.means[~seen], gmap.means[~seen])
    assert not torch.equal(ga.rgb[seen], gmap.rgb[seen])


@pytest.mark.skipif("native" not in available_backends(), reason="native renderer unavailable")
def test_visible_in_any_matches_the_native_culling():
    seq = BoxSequence(n=8, width=24, height=18)
    kf = _keyframe(seq, 0)
    gmap = _map_with_hidden(kf, seq)
    gen = torch.Generator().manual_seed(1)
    gmap.params["means"] = gmap.means + 0.5 * torch.randn(len(gmap), 3, generator=gen)
    r = Renderer.resolve("native")
    for i in (0, 4, 7):
        w2c = torch.linalg.inv(_keyframe(seq, i, yaw_deg=25.0 * i).c2w)
        out = r.render_map(gmap, seq.camera, w2c, features=False)
        mine = visible_in_any(gmap.means, gmap.radii, seq.camera, [w2c], r.near)
        assert 0 < int(mine.sum()) < len(gmap)
        assert torch.equal(mine, out.visible)


def test_visible_in_any_is_the_union_of_project_gaussians_over_the_views():
    # the batched [V, N] culling against the per-view definition, bitwise, on Gaussians
    # scattered around the image border, behind the near plane and with zero radius
    from sgtool.render.projection import project_gaussians

    seq = BoxSequence(n=8, width=24, height=18)
    gen = torch.Generator().manual_seed(3)
    means = torch.randn(4000, 3, generator=gen) * torch.tensor([2.0, 2.0, 1.5])
    radii = 0.2 * torch.rand(4000, generator=gen)
    radii[::97] = 0.0
    w2cs = [torch.linalg.inv(_keyframe(seq, i, yaw_deg=40.0 * i).c2w) for i in (0, 3, 6)]
    want = torch.zeros(4000, dtype=torch.bool)
    for w2c in w2cs:
        want |= project_gaussians(means, radii, seq.camera, w2c, 0.01).visible
    got = visible_in_any(means, radii, seq.camera, w2cs, 0.01)
    assert 0 < int(want.sum()) < 4000
    assert torch.equal(got, want)
    assert torch.equal(visible_in_any(means, radii, seq.camera, [], 0.01), torch.zeros_like(want))


def test_map_subset_take_and_put_back():
    g = GaussianMap.from_points(
        torch.arange(15.0).reshape(5, 3), torch.ones(5), torch.zeros(5, 3), torch.zeros(5, 2)
    )
    mask = torch.tensor([False, True, False, True, False])
    s = MapSubset.take(g, mask)
    assert len(s) == 2 and torch.equal(s.sub.means, g.means[mask])
    s.sub.params["means"] = s.sub.means + 100.0
    s.put_back(g)
    assert torch.equal(g.means[1], torch.tensor([103.0, 104.0, 105.0]))
    assert torch.equal(g.means[0], torch.tensor([0.0, 1.0, 2.0]))
    assert torch.equal(g.means[4], torch.tensor([12.0, 13.0, 14.0]))
