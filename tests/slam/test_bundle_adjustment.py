"""Tests for sgtool.slam.bundle_adjustment on a tiny rendered scene (dense backend)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import Tensor

from sgtool.config import BAConfig, SlamConfig, validate
from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import c2w_to_w2c, pose_from_quaternion_translation
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render import Renderer, render
from sgtool.slam.bundle_adjustment import (
    _warp_loss,
    covisibility,
    select_keyframes,
    select_pairs,
)

CAM = Camera(32, 24, 24.0, 24.0, 15.5, 11.5)
NUM_FEATURES = 4


@dataclass
class _Keyframe:  # the fields BA reads (sgtool.slam.keyframes.Keyframe has them too)
    frame_index: int
    c2w: Tensor
    rgb: Tensor
    depth: Tensor
    labels: Tensor | None
    feature_target: Tensor | None


def _pose(axis_angle, t) -> Tensor:
    a = torch.tensor(axis_angle, dtype=torch.float32)
    angle = a.norm()
    if float(angle) == 0.0:
        q = torch.tensor([1.0, 0, 0, 0])
    else:
        q = torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * a / angle])
    return pose_from_quaternion_translation(q, torch.tensor(t, dtype=torch.float32))


def _plane(origin, u, v, nu: int, nv: int, step: float) -> Tensor:
    """[nu * nv, 3] grid points origin + a u + b v (u, v unit vectors, step metres apart)."""
    a = torch.arange(nu, dtype=torch.float32) * step
    b = torch.arange(nv, dtype=torch.float32) * step
    aa, bb = torch.meshgrid(a, b, indexing="ij")
    o, u, v = (torch.tensor(x, dtype=torch.float32) for x in (origin, u, v))
    return (o + aa.reshape(-1, 1) * u + bb.reshape(-1, 1) * v).reshape(-1, 3)


def _scene() -> GaussianMap:
    """A small room: back wall (z = 2.4 m), floor (y = 0.7 m), left wall (x = -1.0 m) and a
    box, smoothly textured (colour period ~0.7 m, ~1.5 px per Gaussian), three classes."""
    s = 0.2
    parts = [
        _plane([-1.0, -1.2, 2.4], [1, 0, 0], [0, 1, 0], 14, 10, s),  # back wall
        _plane([-1.0, 0.7, 0.8], [1, 0, 0], [0, 0, 1], 14, 9, s),  # floor
        _plane([-1.0, -1.2, 0.8], [0, 1, 0], [0, 0, 1], 10, 9, s),  # left wall
    ]
    box = [
        _plane([0.2, 0.3, 1.5], [1, 0, 0], [0, 1, 0], 3, 3, s),  # front face
        _plane([0.2, 0.3, 1.5], [0, 0, 1], [0, 1, 0], 3, 3, s),  # left face
        _plane([0.2, 0.3, 1.5], [1, 0, 0], [0, 0, 1], 3, 3, s),  # top face
    ]
    means = torch.cat(parts + box)
    classes = torch.cat(
        [torch.full((len(p),), 0) for p in parts[:1]]
        + [torch.full((len(p),), 1) for p in parts[1:]]
        + [torch.full((len(p),), 2) for p in box]
    )
    freq = 1.3 * torch.tensor([[5.0, 3.0, 4.0], [-3.0, 6.0, 2.0], [2.0, -4.0, 7.0]])
    rgb = 0.5 + 0.4 * torch.sin(means @ freq.T + torch.tensor([0.0, 1.0, 2.0]))
    emb = torch.nn.functional.one_hot(classes, NUM_FEATURES).float()
    return GaussianMap.from_points(means, torch.full((len(means),), 0.8 * s), rgb, emb, 0.97)


GT_POSES = [
    _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    _pose([0.0, 0.04, 0.0], [0.06, -0.02, 0.03]),
    _pose([0.02, 0.08, 0.0], [0.12, 0.0, 0.05]),
]


def _keyframes(gmap: GaussianMap) -> list[_Keyframe]:
    kfs = []
    with torch.no_grad():
        for i, c2w in enumerate(GT_POSES):
            out = render(*gmap.render_inputs(), CAM, c2w_to_w2c(c2w), backend="dense")
            sil = out.silhouette
            depth = torch.where(sil > 0.5, out.depth / sil.clamp_min(1e-3), torch.zeros_like(sil))
            labels = out.features.argmax(-1)
            kfs.append(_Keyframe(i * 5, c2w.clone(), out.rgb, depth, labels, out.features))
    return kfs


def _pose_error(a: Tensor, b: Tensor) -> tuple[float, float]:
    dt = float((a[:3, 3] - b[:3, 3]).norm())
    cos = float(((a[:3, :3].T @ b[:3, :3]).diagonal().sum() - 1) / 2)
    return dt, math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _cfg(**ba) -> SlamConfig:
    """The paper's render-stage BA alone (no geometric term, no guard: its min_gain rule only);
    the geometric term and the guard are tested in test_ba_geometry.py."""
    cfg = SlamConfig()
    cfg.render.backend = "dense"
    ba = {"terms": ["sem", "rgb", "depth"], "guard": False} | ba
    cfg.ba = BAConfig(enabled=True, window=3, **ba)
    return cfg


def bundle_adjust(gmap, keyframes, camera, cfg: SlamConfig, **kwargs):
    """``bundle_adjust`` with the sections of ``cfg`` and its (dense, CPU) renderer."""
    from sgtool.slam.bundle_adjustment import bundle_adjust as ba

    renderer = Renderer.from_config(cfg.render, "cpu")
    return ba(gmap, keyframes, camera, cfg.ba, cfg.mapping, renderer, **kwargs)


def test_covisibility_and_pairs():
    gmap = _scene()
    kfs = _keyframes(gmap)
    far = _Keyframe(99, _pose([0.0, math.pi, 0.0], [0.0, 0.0, 0.0]), kfs[0].rgb, kfs[0].depth,
                    None, None)  # fmt: skip  # looks backwards: sees nothing of the others
    ov = covisibility(kfs + [far], CAM, samples=200)
    assert ov.shape == (4, 4)
    torch.testing.assert_close(ov.diagonal(), torch.ones(4))
    assert (ov[:3, :3] > 0.6).all()  # small motions: mostly co-visible
    assert (ov[3, :3] == 0).all() and (ov[:3, 3] == 0).all()
    pairs = select_pairs(ov, min_overlap=0.2, max_pairs=0)
    assert sorted(pairs) == [(i, j) for i in range(3) for j in range(3) if i != j]
    assert len(select_pairs(ov, 0.2, 2)) == 2
    assert select_pairs(ov, 1.01, 0) == []


def test_pairs_per_view_keep_every_view_linked():
    # a chain of 6 views, each seeing its neighbours best (overlap 0.9 - 0.15 |i - j|):
    # a plain cap of 6 pairs goes to the most co-visible ones only, per_view = 1 links
    # every view to its best partner (both directions) before the cap
    m = 6
    idx = torch.arange(m, dtype=torch.float32)
    ov = (0.9 - 0.15 * (idx[:, None] - idx[None, :]).abs()).clamp_min(0.0)
    ov.fill_diagonal_(1.0)
    ov[0, 1] = ov[1, 0] = 0.95  # views 0 and 1 see each other best
    capped = select_pairs(ov, 0.2, 6)
    assert len(capped) == 6 and {(0, 1), (1, 0)} <= set(capped)
    linked = select_pairs(ov, 0.2, 0, per_view=1)
    assert all(any(k in p for p in linked) for k in range(m))  # every view has a partner
    assert all(abs(i - j) == 1 for i, j in linked)  # its best partner: a neighbour
    assert all((j, i) in linked for i, j in linked)  # both directions
    assert len(select_pairs(ov, 0.2, 0, per_view=2)) > len(linked)


def test_window_selection_prefers_covisible_keyframes():
    gmap = _scene()
    kfs = _keyframes(gmap)
    far = _Keyframe(7, _pose([0.0, math.pi, 0.0], [0.0, 0.0, 0.0]), kfs[0].rgb, kfs[0].depth,
                    None, None)  # fmt: skip
    history = [kfs[0], far, kfs[1], kfs[2]]
    cov = select_keyframes(history, CAM, BAConfig(window=3), "cpu")
    assert [kf.frame_index for kf in cov] == [0, 5, 10]  # the backwards keyframe is skipped
    recent = select_keyframes(history, CAM, BAConfig(window=3, selection="recent"), "cpu")
    assert [kf.frame_index for kf in recent] == [7, 5, 10]
    assert select_keyframes(history, CAM, BAConfig(window=0), "cpu") == []


@pytest.mark.slow
def test_ba_reduces_perturbed_keyframe_pose_error():
    # keyframe 1 is 4.9 cm / 1.7 deg off; its pose (and keyframe 2's) are refined with all
    # warp terms and the observation loss against the (true) map
    gmap = _scene()
    kfs = _keyframes(gmap)
    kfs[1].c2w = GT_POSES[1] @ _pose([0.0, 0.0, 0.03], [0.02, -0.02, 0.04])
    before = _pose_error(kfs[1].c2w, GT_POSES[1])
    anchor = kfs[0].c2w.clone()
    c2w_obj = kfs[1].c2w
    means = gmap.params["means"].clone()
    cfg = _cfg(iterations=25, lr_quat=0.004, lr_trans=0.004, map_lr_scale=0.0)
    stats = bundle_adjust(gmap, kfs, CAM, cfg, classifier=None)
    after = _pose_error(kfs[1].c2w, GT_POSES[1])
    assert stats["skipped"] == "" and not stats["reverted"]
    assert stats["pairs"] == 6 and stats["iterations"] == 25
    assert stats["loss_after"] < 0.9 * stats["loss_before"]  # measured 0.062 -> 0.053
    assert kfs[1].c2w is c2w_obj  # updated in place
    assert torch.equal(kfs[0].c2w, anchor)  # gauge: oldest keyframe fixed
    assert torch.equal(gmap.params["means"], means)  # map_lr_scale=0: poses only
    assert after[0] < 0.5 * before[0], (before, after)  # measured: 4.9 -> 1.8 cm
    assert after[1] < 0.9 * before[1], (before, after)  # measured: 1.7 -> 1.35 deg
    # the keyframe that was right stays close (measured 0.9 cm)
    assert _pose_error(kfs[2].c2w, GT_POSES[2])[0] < 0.013


def test_warp_loss_is_small_at_true_poses_and_grows_with_pose_error():
    # renders at the true poses; the warp uses either those poses or a wrong one for view 1
    gmap = _scene()
    ba = BAConfig(occlusion_threshold_m=0.05)
    K = torch.as_tensor(CAM.K, dtype=torch.float32)  # noqa: N806
    with torch.no_grad():
        outs = {
            k: render(*gmap.render_inputs(), CAM, c2w_to_w2c(c), backend="dense")
            for k, c in enumerate(GT_POSES)
        }
    pairs = [(i, j) for i in range(3) for j in range(3) if i != j]

    def loss(c2ws, terms):
        cfg = BAConfig(terms=terms, occlusion_threshold_m=ba.occlusion_threshold_m)
        w2cs = {k: c2w_to_w2c(c) for k, c in c2ws.items()}
        return float(_warp_loss(outs, pairs, c2ws, w2cs, K, cfg, 0.01))

    true = dict(enumerate(GT_POSES))
    slid, pushed = dict(true), dict(true)
    slid[1] = GT_POSES[1] @ _pose([0.0, 0.0, 0.0], [0.15, 0.0, 0.0])  # ~1.5 px sideways
    pushed[1] = GT_POSES[1] @ _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.03])  # 3 cm forward
    for terms in (["rgb"], ["sem"]):
        assert loss(slid, terms) > 1.5 * loss(true, terms), terms
    # depth residuals within the occlusion threshold (5 cm) grow with the error along z
    assert loss(pushed, ["depth"]) > 1.5 * loss(true, ["depth"])
    # absolute scale: at the true poses only resampling error remains
    assert loss(true, ["depth"]) < 0.015  # metres (x depth_weight 1): bilinear taps at edges
    assert loss(true, ["rgb"]) < 0.5 * 0.05  # rgb L1 below 0.05, x rgb_weight 0.5
    # the combined loss is the weighted sum of the terms
    all3 = loss(true, ["sem", "rgb", "depth"])
    parts = sum(loss(true, [t]) for t in ("sem", "rgb", "depth"))
    assert abs(all3 - parts) < 1e-6


def test_skips_and_validation():
    gmap = _scene()
    kfs = _keyframes(gmap)
    one = bundle_adjust(gmap, kfs[:1], CAM, _cfg())
    assert one["skipped"] and one["iterations"] == 0
    empty = bundle_adjust(GaussianMap.empty(NUM_FEATURES), kfs, CAM, _cfg())
    assert empty["skipped"] == "the map is empty"
    # the choices are checked with the rest of the config (config.validate)
    with pytest.raises(ConfigError, match="ba.terms has unknown entries"):
        validate(_cfg(terms=["sem", "colour"]))
    with pytest.raises(ConfigError, match="ba.selection = 'newest'; use covisible or recent"):
        validate(_cfg(selection="newest"))


def test_divergent_step_is_reverted():
    gmap = _scene()
    kfs = _keyframes(gmap)
    poses = [kf.c2w.clone() for kf in kfs]
    means = gmap.params["means"].clone()
    stats = bundle_adjust(gmap, kfs, CAM, _cfg(iterations=1, lr_quat=0.5, lr_trans=0.5))
    assert stats["reverted"]
    assert stats["loss_after"] >= stats["loss_before"]
    for kf, p in zip(kfs, poses, strict=True):
        assert torch.equal(kf.c2w, p)
    assert torch.equal(gmap.params["means"], means)


@pytest.mark.slow
def test_extra_frames_are_refined_with_the_keyframes():
    # view 1 joins as a non-keyframe frame (``frames``), 4.9 cm / 1.7 deg off; keyframes 0
    # (gauge) and 2 are right
    gmap = _scene()
    kfs = _keyframes(gmap)
    frame = kfs[1]
    frame.c2w = GT_POSES[1] @ _pose([0.0, 0.0, 0.03], [0.02, -0.02, 0.04])
    before = _pose_error(frame.c2w, GT_POSES[1])
    anchor = kfs[0].c2w.clone()
    cfg = _cfg(iterations=25, lr_quat=0.004, lr_trans=0.004, map_lr_scale=0.0)
    cfg.ba.window = 2
    stats = bundle_adjust(gmap, [kfs[0], kfs[2]], CAM, cfg, frames=[frame])
    after = _pose_error(frame.c2w, GT_POSES[1])
    assert stats["keyframes"] == [0, 10, 5] and not stats["reverted"]
    assert torch.equal(kfs[0].c2w, anchor)  # the gauge is still the oldest keyframe
    assert after[0] < 0.5 * before[0], (before, after)
    assert _pose_error(kfs[2].c2w, GT_POSES[2])[0] < 0.013


@pytest.mark.slow
def test_ba_reduces_drift_on_a_tiny_noisy_synthetic_sequence(tmp_path):
    # the drift recipe of docs/bundle_adjustment.md on a tiny `sgtool synth` scene: 1 cm depth
    # noise, 8 tracking iterations; BA with its defaults (every 8 frames here) must cut the ATE
    from sgtool.config import load_config
    from sgtool.data import open_sequence
    from sgtool.metrics.trajectory import ate
    from sgtool.slam.pipeline import SlamPipeline
    from sgtool.synth import SynthConfig, write_scene

    write_scene(tmp_path / "S", SynthConfig(frames=20, width=64, height=48, seed=7,
                                            depth_noise=0.01))  # fmt: skip
    seq = open_sequence(tmp_path / "S", None)
    # photometric tracking alone (no odometry guess, no early stop): the synthetic recipe's
    # odometry start removes this drift (0.37 cm, nothing left for BA to cut)
    drift = ["device=cpu", "data.downscale=1.0", "tracking.iterations=8", "mapping.iterations=10",
             "mapping.first_iterations=60", "checkpoint.every=0", "eval.every=100",
             "tracking.odometry=off", "tracking.converge_patience=0"]  # fmt: skip

    def ate_cm(extra: list[str]) -> float:
        p = SlamPipeline(load_config("synthetic", drift + extra), seq)
        p.run(None)
        return ate(p.estimated_c2w(), np.stack(p.gt_poses))["rmse_cm"]

    without = ate_cm(["ba.enabled=false"])  # the synthetic recipe turns (geometric) BA on
    # the paper's render-stage BA (the geometric term finds no normals on 1 cm noise at 64x48),
    # with the [ba] defaults the synthetic recipe changes put back
    defaults = ["ba.optimise=both", "ba.recent_frames=4", "ba.geo_partners=0",
                "ba.geo_max_pairs=48", "ba.geo_samples=1200", "ba.geo_iterations=6"]  # fmt: skip
    with_ba = ate_cm(["ba.enabled=true", "ba.every=8", "ba.terms=sem,rgb,depth", "ba.guard=false",
                      *defaults])  # fmt: skip
    assert with_ba < 0.85 * without, (without, with_ba)  # measured 2.06 -> 1.58 cm


def test_window_after_a_loop_correction_is_the_moved_keyframes_after_a_gauge():
    from sgtool.slam.pipeline import _loop_window

    kfs = [_Keyframe(5 * k, torch.eye(4), None, None, None, None) for k in range(6)]
    before = [kf.c2w.clone() for kf in kfs]
    assert _loop_window(kfs, before, 8) == []  # nothing moved
    for k, dx in ((3, 0.01), (4, 0.03), (5, 0.02)):
        kfs[k].c2w = kfs[k].c2w.clone()
        kfs[k].c2w[0, 3] = dx
    assert _loop_window(kfs, before, 8) == kfs[2:]  # gauge: keyframe 2, the newest unmoved
    assert _loop_window(kfs, before, 3) == [kfs[2], kfs[4], kfs[5]]  # the two most moved
    kfs[0].c2w = kfs[0].c2w.clone()
    kfs[0].c2w[1, 3] = 0.05  # the first keyframe moved too: no unmoved gauge before them
    assert _loop_window(kfs, before, 3) == [kfs[0], kfs[4]]
