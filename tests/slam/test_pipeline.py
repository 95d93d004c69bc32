"""The SLAM loop on a tiny analytic box scene: tracking bound, bad frames, resume equality."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sgtool.config import load_config
from sgtool.run_folder import load_checkpoint_dict, load_run
from sgtool.slam.pipeline import SlamPipeline

_spec = importlib.util.spec_from_file_location(
    "box_scene", Path(__file__).with_name("box_scene.py")
)
box_scene = importlib.util.module_from_spec(_spec)
sys.modules["box_scene"] = box_scene
_spec.loader.exec_module(box_scene)

TINY = [
    "device=cpu",
    "render.backend=reference",
    "data.downscale=1.0",
    "tracking.iterations=10",
    "mapping.iterations=3",
    "mapping.first_iterations=8",
    "keyframes.every=2",
    "checkpoint.every=0",
]


@pytest.fixture
def one_thread():
    """The reference backend's backward accumulates in a thread-dependent order; bitwise
    equality (resume) is promised per thread count, so pin one thread here."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _pipeline(n=5, extra=(), **kw) -> SlamPipeline:
    seq = box_scene.BoxSequence(n=n, width=32, height=24, **kw)
    return SlamPipeline(load_config(None, TINY + list(extra)), seq)


@pytest.mark.slow
def test_tracks_tiny_box_and_writes_checkpoint(tmp_path):
    p = _pipeline(n=4)
    p.run(tmp_path)
    assert len(p.poses) == 4 and p.next_frame == 4
    err = [np.linalg.norm(p.poses[i][:3, 3] - p.gt_poses[i][:3, 3]) for i in range(4)]
    assert err[0] == 0.0  # anchored at ground truth
    assert max(err) < 0.03  # 1 cm/frame motion, 32x24 pixels: within 3 cm
    run = load_run(tmp_path)
    assert run.c2w.shape == (4, 4, 4) and run.next_frame == 4
    assert run.class_names == [f"wall{i}" for i in range(6)]
    assert run.keyframes == [0, 2]
    assert len(run.map) == len(p.gmap) > 0
    np.testing.assert_array_equal(run.c2w, np.stack(p.poses))


@pytest.mark.slow
def test_bad_depth_frame_is_skipped_not_nan():
    p = _pipeline(n=4, bad_frames=(2,))
    p.run()
    st = p.stats[2]
    assert st.skipped and not st.mapped and "no valid depth" in st.warnings[0]
    for v in p.gmap.params.values():
        assert bool(torch.isfinite(v).all())
    assert np.isfinite(np.stack(p.poses)).all()
    # skipped frame got the constant-velocity guess from frames 0 and 1
    np.testing.assert_allclose(p.poses[2], p.poses[1] @ np.linalg.inv(p.poses[0]) @ p.poses[1])


@pytest.mark.slow
def test_holdout_frames_are_never_mapped_or_keyframes(tmp_path):
    p = _pipeline(n=5, extra=["eval.holdout_every=2", "keyframes.every=1"])
    p.run(tmp_path)
    assert p.holdout == [2, 4]
    assert [kf.frame_index for kf in p.keyframes] == [0, 1, 3]
    assert not p.stats[2].mapped and p.stats[3].mapped
    assert load_checkpoint_dict(tmp_path)["extra"]["holdout"] == [2, 4]


BA_RESUME = ["ba.enabled=true", "ba.every=4", "ba.min_gain=0", "ba.iterations=3"]
ROBUST_RESUME = [  # odometry guess (its reference frame is reloaded on resume), early stop
    "tracking.odometry=previous",
    "tracking.converge_patience=3",
    "tracking.fail_factor=5",
    "tracking.min_inlier_share=0.3",
]

ODOMETRY_RESUME = [  # odometry images at their own size (both cached), the map as reference
    "tracking.odometry=both",
    "tracking.odometry_method=point_to_plane,hybrid",
    "tracking.odometry_downscale=2.0",
    "tracking.start=odometry",
    "tracking.iterations=3",
]

REFERENCE_RESUME = [  # the odometry reference is frame 0 for frames 1-3: the resumed run at
    # frame 3 must take it against frame 0, not the last good frame 2
    "tracking.odometry=previous",
    "tracking.odometry_reference_every=3",
    "tracking.start=odometry",
    "tracking.iterations=0",
]
# the seeded test drift (tracking.odometry_noise_*) is a function of (seed, frame): resumable
NOISE_RESUME = [*REFERENCE_RESUME, "tracking.odometry_noise_m=0.002",
                "tracking.odometry_noise_deg=0.2"]  # fmt: skip
# the mapping schedule (mapping.keyframe_iterations) is a function of the frame index
SCHEDULE_RESUME = ["mapping.iterations=1", "mapping.keyframe_iterations=5"]
RESUME_CASES = {"no-ba": [], "ba": BA_RESUME, "robust-tracking": ROBUST_RESUME,
                "odometry-first": ODOMETRY_RESUME, "odometry-reference": REFERENCE_RESUME,
                "noise": NOISE_RESUME, "keyframe-schedule": SCHEDULE_RESUME}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("extra", list(RESUME_CASES.values()), ids=list(RESUME_CASES))
def test_resume_after_interrupt_equals_uninterrupted(tmp_path, monkeypatch, one_thread, extra):
    # with BA the checkpoint at frame 3 also holds the kept non-keyframe frame 1, which the
    # BA call at frame 4 refines
    n = 6 if extra == BA_RESUME else 5
    ref = _pipeline(n=n, extra=extra)
    ref.run()

    p = _pipeline(n=n, extra=extra)
    calls = {"n": 0}
    orig = p.mapper.optimize

    def flaky(*a, **k):  # Ctrl-C in the middle of mapping frame 3
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return orig(*a, **k)

    monkeypatch.setattr(p.mapper, "optimize", flaky)
    with pytest.raises(KeyboardInterrupt):
        p.run(tmp_path)
    ck = load_checkpoint_dict(tmp_path)
    assert ck["next_frame"] == 3 and np.asarray(ck["c2w"]).shape == (3, 4, 4)
    assert ck["extra"]["ba_frames"] == ([1] if extra == BA_RESUME else [])

    q = _pipeline(n=n, extra=extra)
    q.load_checkpoint(ck)
    q.run(tmp_path)
    np.testing.assert_array_equal(np.stack(q.poses), np.stack(ref.poses))
    for k in ref.gmap.params:
        assert torch.equal(q.gmap.params[k], ref.gmap.params[k])
    assert torch.equal(q.classifier.weight, ref.classifier.weight)


@pytest.mark.parametrize("keyframe_iterations", [-1, 0, 7])
def test_mapping_schedule_gives_keyframes_their_own_iterations(monkeypatch, keyframe_iterations):
    # keyframes.every = 2 (TINY): frames 2 and 4 become keyframes; frame 0 is the first pass
    p = _pipeline(n=5, extra=[f"mapping.keyframe_iterations={keyframe_iterations}"])
    seen: list[int] = []
    orig = p.mapper.optimize

    def spy(gmap, classifier, current, window, iterations, *a, **k):
        seen.append(iterations)
        return orig(gmap, classifier, current, window, iterations, *a, **k)

    monkeypatch.setattr(p.mapper, "optimize", spy)
    p.run()
    kf = 3 if keyframe_iterations < 0 else keyframe_iterations
    assert seen == [8, 3, kf, 3, kf]
    assert [s.keyframe for s in p.stats] == [True, False, True, False, True]


@pytest.mark.slow
@pytest.mark.parametrize("recent", [0, 1])
def test_bundle_adjustment_hook_keeps_trajectory_consistent(monkeypatch, recent):
    """A fake BA moves the last keyframe by 1 cm (x), the first by 2 cm (y) and, with
    ``ba.recent_frames=1``, the newest non-keyframe frame by 3 cm (z): the refined poses are
    copied into the trajectory and the other frames blend the corrections of the anchors
    around them."""
    import types

    calls, pre = [], []

    def fake_bundle_adjust(gmap, keyframes, camera, ba, mapping, renderer, *, classifier,
                           frames=None):  # fmt: skip
        calls.append(([kf.frame_index for kf in keyframes], [f.frame_index for f in frames or []]))
        pre.extend(q.copy() for q in p.poses)
        new = keyframes[-1].c2w.clone()
        new[0, 3] += 0.01
        keyframes[-1].set_c2w(new)
        first = keyframes[0].c2w.clone()
        first[1, 3] += 0.02
        keyframes[0].set_c2w(first)
        for f in frames or []:
            moved = f.c2w.clone()
            moved[2, 3] += 0.03
            f.set_c2w(moved)
        return {"seconds": 0.0}

    fake = types.ModuleType("sgtool.slam.bundle_adjustment")
    fake.bundle_adjust = fake_bundle_adjust
    monkeypatch.setitem(sys.modules, "sgtool.slam.bundle_adjustment", fake)
    extra = ["ba.enabled=true", "ba.every=3", "keyframes.every=2", f"ba.recent_frames={recent}"]
    p = _pipeline(n=5, extra=extra)
    for i in range(3):
        p.step(p.load_frame(i))
    st = p.step(p.load_frame(3))  # BA runs at i = 3 with keyframes 0 and 2 (+ frame 3)
    assert calls == [([0, 2], [3] if recent else [])] and p.ba_seconds > 0 and not st.keyframe
    assert p.ba_frames == []  # the kept frames are dropped after the call
    assert p.poses[2][0, 3] == pytest.approx(pre[2][0, 3] + 0.01, abs=1e-6)
    assert p.poses[0][1, 3] == pytest.approx(pre[0][1, 3] + 0.02, abs=1e-6)
    np.testing.assert_allclose(p.poses[2], p.keyframes[-1].c2w.double().numpy(), atol=1e-7)
    # frame 1, halfway between keyframes 0 and 2: half of each (translation-only) correction
    expect = pre[1].copy()
    expect[:3, 3] += [0.005, 0.01, 0.0]
    np.testing.assert_allclose(p.poses[1], expect, atol=1e-6)
    if recent:  # frame 3 was refined itself
        assert p.poses[3][2, 3] == pytest.approx(pre[3][2, 3] + 0.03, abs=1e-6)
    else:  # frame 3 (after the last keyframe) moved by its correction
        delta = p.poses[2] @ np.linalg.inv(pre[2])
        np.testing.assert_allclose(p.poses[3], delta @ pre[3], atol=1e-6)
    p.step(p.load_frame(4))  # 4 % 3 != 0, but it is the last frame: ba.final calls again
    assert len(calls) == 2 and calls[1] == ([0, 2, 4], [])


@pytest.mark.parametrize("move_map", [True, False])
def test_accepted_poses_only_ba_moves_the_gaussians_with_their_frames(monkeypatch, move_map):
    """A fake poses-only BA moves keyframe 2 by 1 cm (x) and says so (``poses_moved``): with
    ``ba.move_map`` the Gaussians born at frame 2 move by the same 1 cm, those born at frame 0
    (whose keyframe stayed) do not move; without it nothing in the map changes."""
    import types

    def fake_bundle_adjust(gmap, keyframes, camera, ba, mapping, renderer, *, classifier,
                           frames=None):  # fmt: skip
        new = keyframes[-1].c2w.clone()
        new[0, 3] += 0.01
        keyframes[-1].set_c2w(new)
        return {"seconds": 0.0, "poses_moved": True, "map_changed": False}

    fake = types.ModuleType("sgtool.slam.bundle_adjustment")
    fake.bundle_adjust = fake_bundle_adjust
    monkeypatch.setitem(sys.modules, "sgtool.slam.bundle_adjustment", fake)
    extra = ["ba.enabled=true", "ba.every=2", "keyframes.every=2", "ba.recent_frames=0",
             "ba.final=false", f"ba.move_map={str(move_map).lower()}"]  # fmt: skip
    p = _pipeline(n=5, extra=extra)
    p.step(p.load_frame(0))
    p.step(p.load_frame(1))
    means = {}

    def snapshot(pipe, frame_index):
        # the box scene adds few Gaussians after frame 0: say every other one was born at 2
        anchors = pipe.gmap.anchors.clone()
        anchors[1::2] = 2
        pipe.gmap.anchors = anchors
        means[frame_index] = pipe.gmap.params["means"].detach().clone()

    orig = p._bundle_adjust
    monkeypatch.setattr(p, "_bundle_adjust", lambda **kw: (snapshot(p, 2), orig(**kw))[1])
    p.step(p.load_frame(2))  # keyframe 2 (mapped), then BA moves it
    anchors = p.gmap.anchors
    after = p.gmap.params["means"]
    born0, born2 = anchors == 0, anchors == 2
    assert born0.any() and born2.any()
    assert torch.equal(after[born0], means[2][born0])
    shift = after[born2] - means[2][born2]
    if move_map:
        torch.testing.assert_close(shift, torch.tensor([0.01, 0.0, 0.0]).expand_as(shift),
                                   atol=1e-5, rtol=0)  # fmt: skip
    else:
        assert torch.equal(after, means[2])


def _yaw(deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.radians(deg)
    p = np.eye(4)
    p[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    p[:3, 3] = t
    return p


def test_spread_picks_evenly_spaced_items_with_the_last():
    from sgtool.slam.trajectory import spread

    items = list(range(1, 16))
    assert spread(items, 0) == [] and spread([], 3) == []
    assert spread(items, 20) == items
    assert spread(items, 1) == [15]
    picks = spread(items, 6)
    assert len(picks) == 6 and picks[-1] == 15
    assert max(np.diff(picks)) <= 3 and picks[0] <= 3  # gaps of 14 / 6 rounded


def test_propagate_corrections_blends_between_anchors():
    from sgtool.slam.trajectory import propagate_corrections

    poses = [_yaw(2.0 * j, (0.1 * j, 0.0, 0.0)) for j in range(7)]
    old = {0: poses[0], 2: poses[2], 6: poses[6]}
    # anchor 2 rotated by 10 deg about the world y axis and shifted 4 cm; 0 and 6 unmoved
    d2 = _yaw(10.0, (0.0, 0.04, 0.0))
    new = {0: poses[0], 2: d2 @ poses[2], 6: poses[6]}
    out = propagate_corrections(poses, old, new)
    np.testing.assert_array_equal(out[0], poses[0])
    np.testing.assert_allclose(out[2], new[2])
    np.testing.assert_allclose(out[6], poses[6])
    # frame 1: halfway between an unmoved anchor and anchor 2 -> half the correction (5 deg)
    rel = out[1] @ np.linalg.inv(poses[1])
    np.testing.assert_allclose(rel[:3, :3], _yaw(5.0)[:3, :3], atol=1e-9)
    centre = 0.5 * poses[1][:3, 3] + 0.5 * (d2 @ poses[1])[:3, 3]
    np.testing.assert_allclose(out[1][:3, 3], centre, atol=1e-12)
    # frames 3..5 fade out towards anchor 6: 3/4, 1/2, 1/4 of anchor 2's rotation
    for j, frac in ((3, 0.75), (4, 0.5), (5, 0.25)):
        rel = out[j] @ np.linalg.inv(poses[j])
        np.testing.assert_allclose(rel[:3, :3], _yaw(10.0 * frac)[:3, :3], atol=1e-9)
    # after the last anchor: its correction; nothing moved -> nothing changes
    tail = propagate_corrections(poses, {0: poses[0], 4: poses[4]}, {0: poses[0], 4: d2 @ poses[4]})
    np.testing.assert_allclose(tail[6], d2 @ poses[6])
    rel = tail[2] @ np.linalg.inv(poses[2])  # halfway between unmoved 0 and moved 4
    np.testing.assert_allclose(rel[:3, :3], _yaw(5.0)[:3, :3], atol=1e-9)
    same = propagate_corrections(poses, old, dict(old))
    for a, b in zip(same, poses, strict=True):
        np.testing.assert_array_equal(a, b)
