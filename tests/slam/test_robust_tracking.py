"""Robust tracking: the odometry initial guess widens the basin, failed frames are flagged and
never mapped, recovery from the other guess is counted (docs/slam.md, "Tracking")."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from sgtool.config import load_config
from sgtool.data.types import Frame, Sequence
from sgtool.slam.metrics import run_metrics
from sgtool.slam.pipeline import SlamPipeline

if "box_scene" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "box_scene", Path(__file__).with_name("box_scene.py")
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["box_scene"] = _mod
    _spec.loader.exec_module(_mod)
box_scene = sys.modules["box_scene"]

ROBUST = [
    "device=cpu",
    "semantics.source=none",
    "data.downscale=1.0",
    "tracking.iterations=30",
    "tracking.odometry=previous",
    "tracking.converge_patience=5",
    "tracking.min_inlier_share=0.5",
    "tracking.fail_factor=5",
    "mapping.iterations=5",
    "mapping.first_iterations=30",
    "keyframes.every=2",
    "checkpoint.every=0",
]


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _turn_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    r = np.eye(4)
    r[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return r


class RoomSequence(Sequence):
    """Views of the ``sgtool synth`` room (seed 5) at given c2w poses, ray-cast at 80x60."""

    def __init__(self, poses: list[np.ndarray], width: int = 80, height: int = 60):
        from sgtool.synth.render import RoomRenderer
        from sgtool.synth.scene import build_room
        from sgtool.synth.writer import synth_camera

        super().__init__(Path("room"), synth_camera(width, height), name="room")
        self.renderer = RoomRenderer(build_room(5))
        self.poses = poses

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def has_poses(self) -> bool:
        return True

    def load(self, i: int) -> Frame:
        rgb, depth, _ = self.renderer.render(self.camera, self.poses[i])
        return Frame(i, i / 30.0, rgb, depth, self.poses[i].copy())


def _write_folder(seq: Sequence, out: Path) -> Path:
    """``seq`` in the generic folder layout (docs/data.md): PNG colour, uint16 mm depth,
    camera.json and poses.txt, so it can be reopened at any downscale."""
    import json

    import cv2

    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    poses = []
    for i in range(len(seq)):
        fr = seq[i]
        bgr = cv2.cvtColor(np.round(fr.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(out / "rgb" / f"{i:06d}.png"), bgr)
        mm = np.clip(np.round(fr.depth_m * 1000.0), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{i:06d}.png"), mm)
        poses.append(" ".join(f"{v:.12g}" for v in fr.c2w.reshape(-1)))
    c = seq.camera
    cam = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy}
    (out / "camera.json").write_text(json.dumps({**cam, "depth_scale": 1000.0}))
    (out / "poses.txt").write_text("\n".join(poses) + "\n")
    return out


def _moved(c2w: np.ndarray, dist_m: float, deg: float) -> np.ndarray:
    """``c2w`` moved ``dist_m`` along a fixed oblique camera-frame direction and turned ``deg``
    about the camera-frame axis (1, 2, 0.5)."""
    axis = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    rel = np.eye(4)
    rel[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    rel[:3, 3] = np.array([3.0, 2.0, 2.0]) / np.sqrt(17.0) * dist_m
    return c2w @ rel


def _pose_error(p: SlamPipeline, i: int) -> tuple[float, float]:
    est, gt = p.poses[i], p.gt_poses[i]
    return float(np.linalg.norm(est[:3, 3] - gt[:3, 3])), rotation_angle_deg(est, gt)


@pytest.mark.slow
def test_odometry_guess_recovers_a_pair_5cm_5deg_apart():
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory

    c2w0 = orbit_trajectory(build_room(5).size, 1, 5)[0]
    seq = RoomSequence([c2w0, _moved(c2w0, 0.05, 5.0)], 160, 120)
    gt = seq[1].c2w
    assert np.linalg.norm(gt[:3, 3] - c2w0[:3, 3]) == pytest.approx(0.05)
    assert rotation_angle_deg(gt, c2w0) == pytest.approx(5.0)
    p = SlamPipeline(load_config(None, ROBUST), seq)
    p.run()
    err_m, err_deg = _pose_error(p, 1)
    assert err_m < 0.002 and err_deg < 0.1, (err_m, err_deg)
    assert p.stats[1].track_start == "odometry" and not p.stats[1].track_failed
    # without the odometry guess the photometric tracker alone ends far from the pose
    q = SlamPipeline(load_config(None, ROBUST + ["tracking.odometry=off"]), seq)
    q.run()
    assert _pose_error(q, 1)[0] > 0.01


class ForeignFrameSequence(box_scene.BoxSequence):
    """The box walk, with frame ``foreign`` replaced by a view of another room (the synthetic
    room of ``sgtool synth``, resized to the box camera)."""

    def __init__(self, foreign_rgb, foreign_depth, foreign: int, **kw):
        super().__init__(**kw)
        self.foreign, self.f_rgb, self.f_depth = foreign, foreign_rgb, foreign_depth

    def load(self, i):
        f = super().load(i)
        if i == self.foreign:
            f.rgb, f.depth_m, f.labels = self.f_rgb, self.f_depth, np.zeros_like(f.labels)
        return f


@pytest.fixture(scope="module")
def foreign_view():
    import cv2

    from sgtool.synth.render import RoomRenderer
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory
    from sgtool.synth.writer import synth_camera

    room = build_room(5)
    cam = synth_camera(64, 48)
    view = RoomRenderer(room).render(cam, orbit_trajectory(room.size, 1, 5)[0])
    rgb, depth = view[0], view[1]
    rgb = cv2.resize(rgb, (48, 36), interpolation=cv2.INTER_AREA).astype(np.float32)
    depth = cv2.resize(depth, (48, 36), interpolation=cv2.INTER_NEAREST).astype(np.float32)
    return rgb, depth


@pytest.mark.slow
def test_foreign_frame_is_flagged_failed_not_mapped_and_the_run_goes_on(foreign_view, tmp_path):
    seq = ForeignFrameSequence(*foreign_view, foreign=4, n=8, width=48, height=36)
    p = SlamPipeline(load_config(None, ROBUST), seq)
    n_before = {}

    def watch(pipe, st):
        n_before[st.index] = st.num_gaussians

    p.run(tmp_path, on_frame=watch)
    st = p.stats[4]
    assert st.track_failed and not st.mapped and not st.keyframe and st.added == 0
    assert st.track_reason and "tracking failed" in st.warnings[0]
    assert n_before[4] == n_before[3]  # nothing was added or optimised for frame 4
    assert 4 not in [kf.frame_index for kf in p.keyframes]
    assert [s.index for s in p.stats if s.track_failed] == [4]
    for i in (5, 6, 7):  # the run goes on (bound as in test_pipeline's box test: 48x36 px)
        assert p.stats[i].mapped and not p.stats[i].track_failed
        assert _pose_error(p, i)[0] < 0.03, (i, _pose_error(p, i))
    m = run_metrics(p)
    assert m["track_failures"] == 1 and m["tracking_failures"] == [4]
    assert m["track_recovered"] == len(m["track_recovered_frames"])

    from sgtool.slam.outputs import write_outputs

    write_outputs(tmp_path, p, m)
    import json

    rows = [json.loads(x) for x in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert len(rows) == 8 and rows[4]["track_failed"] and rows[4]["track_reason"]
    assert json.loads((tmp_path / "metrics.json").read_text())["track_failures"] == 1


def test_odometry_guess_is_bitwise_repeatable_and_accurate():
    """The tracker's odometry runs Open3D on one thread: multi-threaded, its float32 reductions
    gave a different transform on every call (breaking bitwise-deterministic SLAM runs)."""
    from sgtool.slam.odometry import rgbd_odometry
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory

    c2w0 = orbit_trajectory(build_room(5).size, 1, 5)[0]
    seq = RoomSequence([c2w0, _moved(c2w0, 0.02, 2.0)], 160, 120)
    a, b = seq[0], seq[1]
    runs = [
        rgbd_odometry(b.rgb, b.depth_m, a.rgb, a.depth_m, seq.camera, method="point_to_plane")
        for _ in range(4)
    ]
    assert all(r.ok and 0.5 < r.fitness <= 1 for r in runs)
    for r in runs[1:]:
        np.testing.assert_array_equal(r.source_to_target, runs[0].source_to_target)
    gt = np.linalg.inv(a.c2w) @ b.c2w  # source (frame 1) to target (frame 0) camera
    err = np.linalg.inv(gt) @ runs[0].source_to_target
    assert np.linalg.norm(err[:3, 3]) < 0.001 and rotation_angle_deg(err, np.eye(4)) < 0.05


@pytest.mark.slow
def test_odometry_guesses_per_method_and_reference():
    """``tracking.odometry=both`` with two methods gives four guesses: the previous frame and
    the map rendered at the constant-velocity guess, each point-to-plane and hybrid. Frame 1
    is placed by its odometry alone (no refinement), so the map is right; from a guess 1 cm /
    1 deg short of frame 2, point-to-plane against frame 1 lands within 1 mm (measured 0.2 mm),
    hybrid against frame 1 within half the guess's error (4.0 mm), and the two map-referenced
    guesses closer than the guess (point-to-plane@model 6.1 mm). hybrid@model only just
    improves on the 10 mm guess, and by an amount that float rounding in the five-step map
    moves: 6.0 mm with the conv2d SSIM in mapping, 8.3 mm with the banded-matmul SSIM (equal
    in float64, not in float32), 8.7 mm with the fused native SSIM, 9.0 mm with the fused
    semantic loss and the position-independent opacity sigmoid. The 160x120 map renders a
    compositing-biased depth, and that guess also uses the map's colour."""
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory

    c2w0 = orbit_trajectory(build_room(5).size, 1, 5)[0]
    c2w1 = _moved(c2w0, 0.01, 1.0)
    c2w2 = _moved(c2w1, 0.02, 2.0)
    seq = RoomSequence([c2w0, c2w1, c2w2], 160, 120)
    extra = ["tracking.odometry=both", "tracking.odometry_method=point_to_plane,hybrid"]
    extra += ["tracking.iterations=0", "tracking.start=odometry"]
    p = SlamPipeline(load_config(None, ROBUST + extra), seq)
    for i in range(2):
        p.step(p.load_frame(i))
    assert p.stats[1].track_start == "odometry:point_to_plane"
    assert _pose_error(p, 1)[0] < 0.001
    frame = p.load_frame(2)
    guess = p.guess_pose(2)  # constant velocity: 1 cm / 1 deg short of frame 2
    guess_err = float(np.linalg.norm(guess[:3, 3] - c2w2[:3, 3]))
    assert 0.005 < guess_err < 0.02
    guesses, fitness = p._odometry_guesses(frame, guess)
    names = ["odometry:point_to_plane", "odometry:hybrid"]
    names += [n + "@model" for n in names]
    assert [n for n, _ in guesses] == names and sorted(fitness) == sorted(names)
    errs = {n: float(np.linalg.norm(c[:3, 3] - c2w2[:3, 3])) for n, c in guesses}
    assert errs["odometry:point_to_plane"] < 0.001, errs
    assert rotation_angle_deg(guesses[0][1], c2w2) < 0.05
    assert errs["odometry:hybrid"] < 0.5 * guess_err, (errs, guess_err)
    assert all(errs[n + "@model"] < guess_err for n in names[:2]), (errs, guess_err)
    assert errs["odometry:point_to_plane@model"] < 0.7 * guess_err, (errs, guess_err)
    assert all(0.5 < f <= 1.0 for f in fitness.values()), fitness
    st = p.step(frame)
    assert st.track_start == "odometry:point_to_plane" and not st.track_failed
    assert st.odometry_fitness == fitness["odometry:point_to_plane"]


def test_odometry_reference_is_renewed_every_k_good_frames():
    """``tracking.odometry_reference_every`` = 3: a good frame becomes the reference once it is
    3 frames after the current one; failed and skipped frames never do."""
    from sgtool.slam.state import FrameStats

    p = SlamPipeline(
        load_config(None, ROBUST + ["tracking.odometry_reference_every=3"]),
        box_scene.BoxSequence(n=2, width=16, height=12),
    )
    assert p._odometry_reference() is None
    bad = {3: "track_failed", 8: "skipped"}
    refs = []
    for i in range(11):
        p.stats.append(FrameStats(index=i, **({bad[i]: True} if i in bad else {})))
        refs.append(p._odometry_reference())
    assert refs == [0, 0, 0, 0, 4, 4, 4, 7, 7, 7, 10]
    assert p._last_good() == 10
    p.stats.append(FrameStats(index=11, track_failed=True))
    assert p._last_good() == 10 and p._odometry_reference() == 10


@pytest.mark.slow
def test_odometry_against_an_older_reference_falls_back_to_the_last_good_frame(monkeypatch):
    """Frames 1 cm / 1 deg apart, reference every 3 frames: frames 1-3 take their odometry
    against frame 0 (within 1 mm of the truth); when it is rejected (here: forced for frame
    2), the guess comes from the last good frame (``odometry@last``)."""
    import sgtool.slam.odometry as odometry
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory

    poses = [orbit_trajectory(build_room(5).size, 1, 5)[0]]
    for _ in range(4):
        poses.append(_moved(poses[-1], 0.01, 1.0))
    seq = RoomSequence(poses, 160, 120)
    extra = ["tracking.odometry_reference_every=3", "tracking.start=odometry"]
    p = SlamPipeline(load_config(None, ROBUST + extra + ["tracking.iterations=0"]), seq)
    orig = odometry.rgbd_odometry
    calls = []

    def first_fails_on_frame_2(*a, **k):
        calls.append(p.next_frame)
        if p.next_frame == 2 and calls.count(2) == 1:
            return odometry.OdometryResult(False, np.eye(4))
        return orig(*a, **k)

    monkeypatch.setattr(odometry, "rgbd_odometry", first_fails_on_frame_2)
    refs = []
    for i in range(5):
        refs.append(p._odometry_reference())
        p.step(p.load_frame(i))
    assert refs == [None, 0, 0, 0, 3]
    assert calls == [1, 2, 2, 3, 4]
    starts = [s.track_start for s in p.stats[1:]]
    assert starts == ["odometry", "odometry@last", "odometry", "odometry"]
    for i in range(1, 5):
        assert not p.stats[i].track_failed
        err_m, err_deg = _pose_error(p, i)
        assert err_m < 0.001 and err_deg < 0.05, (i, err_m, err_deg)


def test_odometry_settings_are_checked():
    from sgtool.errors import ConfigError

    assert load_config(None, ["tracking.odometry_method=point_to_plane, hybrid"])
    with pytest.raises(ConfigError, match="point_to_plane,hybrid"):
        load_config(None, ["tracking.odometry_method=point_to_plane,icp"])
    with pytest.raises(ConfigError, match="off, previous, model or both"):
        load_config(None, ["tracking.odometry=keyframes"])
    with pytest.raises(ConfigError, match="odometry_reference_every must be >= 1"):
        load_config(None, ["tracking.odometry_reference_every=0"])


@pytest.mark.slow
def test_odometry_at_its_own_resolution_is_the_first_start(tmp_path):
    """``tracking.odometry_downscale`` runs the odometry on the source frames at that scale
    (here 160x120 while SLAM runs at 80x60); ``tracking.start=odometry`` starts from it
    without comparing rendered losses, and with no tracking iterations the pose is the
    odometry's own."""
    from sgtool.data import open_sequence
    from sgtool.slam.frames import open_slam_sequence
    from sgtool.slam.odometry import rgbd_odometry
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory

    c2w0 = orbit_trajectory(build_room(5).size, 1, 5)[0]
    folder = _write_folder(RoomSequence([c2w0, _moved(c2w0, 0.02, 2.0)], 160, 120), tmp_path)
    extra = ["data.downscale=0.5", "tracking.odometry_downscale=1.0", "tracking.start=odometry"]
    cfg = load_config(None, ROBUST + extra + ["tracking.iterations=0"])
    p = SlamPipeline(cfg, open_slam_sequence(folder, "folder", cfg.data))
    p.run()
    assert (p.camera.width, p.camera.height) == (80, 60)
    assert (p.odometry_camera.width, p.odometry_camera.height) == (160, 120)
    st = p.stats[1]
    assert st.track_start == "odometry" and st.track_iterations == 0 and not st.track_failed
    err_m, err_deg = _pose_error(p, 1)
    assert err_m < 0.002 and err_deg < 0.1, (err_m, err_deg)
    full = open_sequence(folder, "folder")  # the source frames (mm depth, as SLAM read them)
    a, b = full[0], full[1]
    direct = rgbd_odometry(
        b.rgb, b.depth_m, a.rgb, a.depth_m, full.camera, depth_max_m=float(b.depth_m.max()) + 0.01,
        method="point_to_plane",
    )  # fmt: skip
    np.testing.assert_allclose(p.poses[1], c2w0 @ direct.source_to_target, atol=1e-6)
