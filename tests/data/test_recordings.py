"""Recordings (ROS 1/2 bags, RealSense bags, Record3D .r3d, Stray Scanner folders), each
written here with the format's own writer from a small `sgtool synth` scene with known poses,
then read back through `open_sequence` / `sgtool info` / `sgtool slam`."""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from sgtool.data import open_sequence  # noqa: E402
from sgtool.data import write_recordings as wr  # noqa: E402
from sgtool.data.rosbag import TUM_TOPICS  # noqa: E402
from sgtool.data.tum import PRESETS  # noqa: E402

TUM_RGB, TUM_DEPTH = TUM_TOPICS


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> wr.RawFrames:
    """6 frames of a synthetic room at 80x60, quantised to uint8 colour / uint16 mm."""
    from sgtool.synth import SynthConfig, write_scene

    scene = tmp_path_factory.mktemp("rec") / "scene"
    write_scene(scene, SynthConfig(frames=6, width=80, height=60, seed=3))
    frames = wr.frames_from_sequence(open_sequence(scene))
    assert len(frames.c2w) == 6
    return frames


def _check_frames(seq, raw, *, rgb_tol=0.0, depth_tol_m=1e-6, pose_tol=1e-9, t_offset=0.0):
    """Every frame read back equals the source within the encoding's rounding."""
    assert len(seq) == len(raw.rgb)
    cam = raw.camera
    for name in ("width", "height", "fx", "fy", "cx", "cy"):
        assert getattr(seq.camera, name) == pytest.approx(getattr(cam, name), abs=1e-9), name
    for i in range(len(seq)):
        f = seq[i]
        assert f.rgb.dtype == np.float32 and f.depth_m.dtype == np.float32
        np.testing.assert_allclose(f.rgb * 255.0, raw.rgb[i], atol=rgb_tol * 255 + 1e-3)
        np.testing.assert_allclose(
            f.depth_m, raw.depth_mm[i].astype(np.float64) / 1000.0, atol=depth_tol_m
        )
        assert (f.depth_m == 0).sum() == (raw.depth_mm[i] == 0).sum()
        assert f.timestamp == pytest.approx(raw.timestamps[i] + t_offset, abs=1e-6)
        np.testing.assert_allclose(f.c2w, raw.c2w[i], atol=pose_tol)


# ROS bags ----------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_rosbag_raw_images_read_back_exactly(raw, tmp_path, storage):
    path = wr.write_rosbag(tmp_path / ("rec.bag" if storage == "ros1" else "rec"), raw,
                           storage=storage)  # fmt: skip
    seq = open_sequence(path)
    assert seq.format_name == "rosbag"
    assert seq.pose_source == "topic /camera/pose"
    assert seq.depth_scale == 1000.0 and seq.dropped_frames == 0
    # uint16 mm -> float32 metres: exact up to float32 rounding
    _check_frames(seq, raw, depth_tol_m=1e-6)


@pytest.mark.parametrize(("storage", "suffix"), [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_ros2_storage_file_alone(raw, tmp_path, storage, suffix):
    folder = wr.write_rosbag(tmp_path / "rec", raw, storage=storage)
    single = next(folder.glob(f"*{suffix}"))
    seq = open_sequence(single)
    assert seq.format_name == "rosbag"
    _check_frames(seq, raw)


@pytest.mark.parametrize(
    ("encoding", "compressed"), [("32FC1", False), ("16UC1", True), ("32FC1", True)]
)
def test_rosbag_depth_encodings(raw, tmp_path, encoding, compressed):
    path = wr.write_rosbag(tmp_path / "rec.bag", raw, depth_encoding=encoding,
                           compressed=compressed)  # fmt: skip
    seq = open_sequence(path)
    assert seq.depth_scale == (1.0 if encoding == "32FC1" else 1000.0)
    tol = 1e-6
    if encoding == "32FC1" and compressed:
        # compressedDepth quantises inverse depth: q = A / d + B truncated to an integer,
        # so d is off by at most d^2 / A (A = 100 * 101, the plugin's default quantisation)
        d_max = max(float(d.max()) for d in raw.depth_mm) / 1000.0
        tol = d_max**2 / (100.0 * 101.0) + 1e-6
    _check_frames(seq, raw, depth_tol_m=tol)


def test_topics_ambiguous_error_then_chosen(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "two.bag", raw, extra_rgb_topics=("/cam2/image_raw",))
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "/camera/color/image_raw", "/cam2/image_raw",
                   "--set data.rgb_topic=")  # fmt: skip
    code, out, err = sgtool_cli("info", path, "--set", "data.rgb_topic=/camera/color/image_raw")
    assert code == 0, err
    assert "topics      /camera/color/image_raw  /camera/aligned_depth_to_color/image_raw" in out
    _check_frames(open_sequence(path, rgb_topic="/camera/color/image_raw"), raw)
    # /cam2 has no camera_info beside it
    code, _, err = sgtool_cli("info", path, "--set", "data.rgb_topic=/cam2/image_raw")
    one_line_error(code, err, "/cam2/image_raw", "/cam2/camera_info")


def test_raw_topic_wins_over_its_compressed_twin(raw, tmp_path):
    path = wr.write_rosbag(
        tmp_path / "twin.bag", raw, extra_rgb_topics=("/camera/color/image_raw/compressed",)
    )
    seq = open_sequence(path)
    assert seq.rgb_topic == "/camera/color/image_raw"
    _check_frames(seq, raw)


def test_registered_depth_wins_over_the_raw_depth(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(
        tmp_path / "rs.bag", raw, unregistered_depth_topic="/camera/depth/image_rect_raw"
    )
    seq = open_sequence(path)
    assert seq.depth_topic == "/camera/aligned_depth_to_color/image_raw"
    _check_frames(seq, raw)
    code, _, err = sgtool_cli(
        "info", path, "--set", "data.depth_topic=/camera/depth/image_rect_raw"
    )
    one_line_error(code, err, "/camera/depth/image_rect_raw", "not registered")


def test_association_drops_and_counts_unpaired_frames(raw, tmp_path, sgtool_cli):
    path = wr.write_rosbag(tmp_path / "drop.bag", raw, skip_depth=(2,), depth_offset_s=0.004)
    # frame 2's nearest depth is frame 1's or 3's, 33 ms away: dropped at 20 ms
    seq = open_sequence(path)
    assert seq.dropped_frames == 1 and len(seq) == 5
    assert [f.source_index for f in seq.entries] == [0, 1, 3, 4, 5]
    code, out, err = sgtool_cli("info", path, "--json")
    assert code == 0, err
    assert json.loads(out)["dropped_frames"] == 1
    code, out, _ = sgtool_cli("info", path)
    assert "dropped     1 colour frames without a depth partner" in out
    # with a 40 ms window frame 2 pairs with a neighbour's depth
    assert len(open_sequence(path, max_time_diff_ms=40)) == 6


def test_tum_bag_gets_freiburg_intrinsics(tmp_path):
    rng = np.random.default_rng(0)
    cam = PRESETS["freiburg1"]
    rgb = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(2)]
    depth = [rng.integers(500, 3000, (480, 640)).astype(np.uint16) for _ in range(2)]
    default = wr.Camera(640, 480, 525.0, 525.0, 319.5, 239.5)  # OpenNI default CameraInfo
    frames = wr.RawFrames(default, rgb, depth, [0.0, 1 / 30])
    path = wr.write_rosbag(tmp_path / "rgbd_dataset_freiburg1_xyz.bag", frames,
                           rgb_topic="/camera/rgb/image_color", depth_topic="/camera/depth/image",
                           depth_encoding="32FC1")  # fmt: skip
    seq = open_sequence(path)
    assert seq.preset == "freiburg1"
    assert seq.raw_camera == cam  # the calibrated values, with distortion (undistorted)
    assert seq._undistort_maps is not None
    assert (seq.camera.fx, seq.camera.cy) == (cam.fx, cam.cy)
    assert seq[1].depth_m.shape == (480, 640)
    from sgtool.slam.run import default_recipe

    assert default_recipe(path, None) == "tum"
    # renamed, the bag needs --camera
    renamed = path.rename(tmp_path / "mine.bag")
    assert open_sequence(renamed).preset is None
    assert open_sequence(renamed, camera="freiburg1").raw_camera == cam
    assert default_recipe(renamed, None) == "rgbd-vga"  # a generic 640x480 RGB-D recording


# bad input -----------------------------------------------------------------------------------
def test_truncated_bag(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "cut.bag", raw)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "truncated")


def test_topic_without_camera_info(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "noinfo.bag", raw, camera_info=False)
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "/camera/color/image_raw", "no CameraInfo",
                   "/camera/color/camera_info")  # fmt: skip


def test_unsupported_depth_encoding(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "rvl.bag", raw, compressed=True,
                           depth_format="16UC1; compressedDepth rvl")  # fmt: skip
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, "/camera/aligned_depth_to_color/image_raw/compressedDepth#0",
                   "RVL", "not supported")  # fmt: skip


def test_no_timestamp_match(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "late.bag", raw, depth_offset_s=0.5)
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "/camera/aligned_depth_to_color/image_raw",
                   "within 20 ms", "data.max_time_diff_ms")  # fmt: skip
    code, _, err = sgtool_cli("info", path, "--set", "data.max_time_diff_ms=0")
    one_line_error(code, err, "max_time_diff_ms must be > 0")


def test_info_set_takes_only_reader_keys(raw, tmp_path, sgtool_cli, one_line_error):
    path = wr.write_rosbag(tmp_path / "rec.bag", raw)
    code, _, err = sgtool_cli("info", path, "--set", "tracking.iterations=3")
    one_line_error(code, err, "tracking.iterations", "data.rgb_topic")


# RealSense ---------------------------------------------------------------------------------
def test_realsense_aligned_streams_and_depth_units(raw, tmp_path):
    path = wr.write_realsense_bag(tmp_path / "rs.bag", raw, depth_units_m=0.0001)
    seq = open_sequence(path)
    assert seq.format_name == "realsense"
    assert seq.units_m == 0.0001 and seq.depth_scale == pytest.approx(10000.0)
    assert not seq.registered
    assert seq.depth_topic == "/device_0/sensor_0/Depth_0/image/data"
    assert not seq.has_poses
    for i in range(len(seq)):
        f = seq[i]
        np.testing.assert_array_equal(np.round(f.rgb * 255), raw.rgb[i])
        np.testing.assert_allclose(f.depth_m, raw.depth_mm[i] / 1000.0, atol=1e-6)
        assert f.timestamp == pytest.approx(raw.timestamps[i], abs=1e-6)


def test_realsense_unaligned_depth_is_registered(raw, tmp_path):
    reg = pytest.importorskip("sgtool.data.registration")
    dcam = wr.Camera(80, 60, 44.0, 44.0, 40.0, 30.0)
    c2d = np.eye(4)
    c2d[0, 3] = 0.015  # a 15 mm baseline
    path = wr.write_realsense_bag(tmp_path / "rs.bag", raw, depth_camera=dcam, color_to_depth=c2d)
    seq = open_sequence(path)
    assert seq.registered
    # each stream's tf/0 maps it into the depth (reference) stream: depth -> colour = inv(c2d)
    d2c = np.linalg.inv(c2d)
    np.testing.assert_allclose(seq.rig.depth_to_color, d2c, atol=1e-12)
    assert seq.rig.depth_camera == dcam and seq.rig.color_camera == raw.camera
    depth_1 = raw.depth_mm[1] / 1000.0
    want = reg.register_depth(depth_1, dcam, raw.camera, d2c)
    np.testing.assert_allclose(seq[1].depth_m, want, atol=1e-6)
    # data.register_depth=false: the depth camera's frames, colour resampled into them
    seq = open_sequence(path, register_depth=False)
    assert not seq.registered and seq.camera == dcam
    rgb_1 = raw.rgb[1].astype(np.float32) / 255.0
    want_rgb, want_depth = reg.color_to_depth(rgb_1, depth_1, dcam, raw.camera, d2c)
    np.testing.assert_allclose(seq[1].depth_m, want_depth, atol=1e-6)
    np.testing.assert_allclose(seq[1].rgb, want_rgb, atol=1e-6)


# phones --------------------------------------------------------------------------------------
def test_record3d_reads_back(raw, tmp_path, sgtool_cli):
    pytest.importorskip("lzfse")
    path = wr.write_record3d(tmp_path / "scan.r3d", raw)
    seq = open_sequence(path)
    assert seq.format_name == "record3d" and seq.pose_source == "device"
    # depth stored as float32 metres: exact; colour JPEG'd at 2x and area-resized back
    _check_frames(seq, raw, rgb_tol=6 / 255, depth_tol_m=0.0, pose_tol=1e-9)
    code, out, err = sgtool_cli("info", path)
    assert code == 0, err
    assert "gt poses    device" in out


def test_stray_reads_back(raw, tmp_path):
    path = wr.write_stray(tmp_path / "stray", raw)
    seq = open_sequence(path)
    assert seq.format_name == "stray" and seq.pose_source == "device"
    cam = raw.camera
    assert (seq.camera.fx, seq.camera.cx) == pytest.approx((cam.fx, cam.cx), abs=1e-6)
    for i in (0, 3, 1):  # out of order: the video is reopened
        f = seq[i]
        np.testing.assert_allclose(f.depth_m, raw.depth_mm[i] / 1000.0, atol=1e-6)
        np.testing.assert_allclose(f.c2w, raw.c2w[i], atol=1e-9)
        # mp4v is lossy: the mean colour error stays at a few grey levels
        assert np.abs(f.rgb * 255.0 - raw.rgb[i]).mean() < 4.0
        assert f.timestamp == pytest.approx(raw.timestamps[i], abs=1e-9)


def test_zip_that_is_not_record3d(tmp_path, sgtool_cli, one_line_error):
    path = tmp_path / "notes.r3d"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "hello")
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "not a Record3D file", "no metadata")
    code, _, err = sgtool_cli("info", path, "--format", "rosbag")
    one_line_error(code, err, str(path))


def test_missing_extra_names_it(raw, tmp_path, sgtool_cli, one_line_error, monkeypatch):
    pytest.importorskip("lzfse")
    r3d = wr.write_record3d(tmp_path / "scan.r3d", raw)
    bag = wr.write_rosbag(tmp_path / "rec.bag", raw)
    monkeypatch.setitem(sys.modules, "lzfse", None)  # import lzfse -> ImportError
    monkeypatch.setitem(sys.modules, "rosbags", None)
    code, _, err = sgtool_cli("info", r3d)
    one_line_error(code, err, str(r3d), "pip install 'sgtool[phone]'")
    code, _, err = sgtool_cli("info", bag, "--format", "rosbag")
    one_line_error(code, err, str(bag), "pip install 'sgtool[ros]'")


def test_unknown_file_is_an_error(tmp_path, sgtool_cli, one_line_error):
    path = tmp_path / "x.bin"
    path.write_bytes(b"\0" * 64)
    code, _, err = sgtool_cli("info", path)
    one_line_error(code, err, str(path), "not a recording of any known format")
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 4), np.uint8))
    code, _, err = sgtool_cli("info", tmp_path / "a.png", "--format", "folder")
    one_line_error(code, err, "is not a folder")


# end to end ----------------------------------------------------------------------------------
def _write_folder(path: Path, raw: wr.RawFrames) -> Path:
    (path / "rgb").mkdir(parents=True)
    (path / "depth").mkdir()
    for i in range(len(raw.rgb)):
        cv2.imwrite(str(path / "rgb" / f"{i:04d}.png"), cv2.cvtColor(raw.rgb[i], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(path / "depth" / f"{i:04d}.png"), raw.depth_mm[i])
    c = raw.camera
    (path / "camera.json").write_text(json.dumps(
        {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
         "depth_scale": 1000}
    ))  # fmt: skip
    (path / "poses.txt").write_text(
        "".join(" ".join(f"{x:.17g}" for x in m.ravel()) + "\n" for m in raw.c2w)
    )
    return path


@pytest.mark.slow
def test_slam_on_a_bag_matches_the_folder(raw, tmp_path, sgtool_cli):
    folder = _write_folder(tmp_path / "folder", raw)
    bag = wr.write_rosbag(tmp_path / "rec.bag", raw, compressed=True)
    ates = []
    for src in (folder, bag):
        out = tmp_path / f"run_{src.name}"
        code, _, err = sgtool_cli("slam", src, "--out", out, "--recipe", "synthetic",
                                  "--set", "data.downscale=1", "--semantics", "none")  # fmt: skip
        assert code == 0, err
        ates.append(json.loads((out / "metrics.json").read_text())["ate_rmse_cm"])
    # the same uint8 colour and uint16 depth reach SLAM from both: the same trajectory
    assert ates[0] < 5.0
    assert ates[1] == pytest.approx(ates[0], rel=1e-6, abs=1e-6)


@pytest.mark.data
def test_tum_bag_reads_as_the_tum_folder(tmp_path, tum_fr1_xyz):
    """A bag in TUM's own layout (rgb8 colour, 32FC1 depth on their topics, the real
    unsynchronised stamps) of the first 8 frames of the real fr1/xyz reads back exactly as the
    TUM folder reader reads the folder: same association, intrinsics, undistortion, pixels."""
    from rosbags.rosbag1 import Writer

    src = tum_fr1_xyz
    folder = open_sequence(src, stop=8)
    rows = {}
    for name in ("rgb", "depth"):
        lines = [ln.split() for ln in (src / f"{name}.txt").read_text().splitlines()]
        rows[name] = [(float(t), src / f) for t, f in (ln for ln in lines if ln[0][0] != "#")][:10]
    ros = wr.RosMessages(True)
    path = tmp_path / "rgbd_dataset_freiburg1_xyz.bag"
    with Writer(path) as w:
        c_rgb = w.add_connection(TUM_RGB, "sensor_msgs/msg/Image", typestore=ros.ts)
        c_depth = w.add_connection(TUM_DEPTH, "sensor_msgs/msg/Image", typestore=ros.ts)
        for t, f in rows["rgb"]:
            rgb = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
            w.write(c_rgb, int(t * 1e9), ros.serialize(ros.image(t, rgb, "rgb8")))
        for t, f in rows["depth"]:
            d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(5000)
            d[d == 0] = np.nan  # the OpenNI driver's invalid depth
            w.write(c_depth, int(t * 1e9), ros.serialize(ros.image(t, d, "32FC1")))
    bag = open_sequence(path, stop=8)
    assert bag.preset == folder.preset == "freiburg1"
    assert bag.camera == folder.camera
    assert [e.timestamp for e in bag.entries] == [e.timestamp for e in folder.entries]
    for i in range(len(folder)):
        a, b = folder[i], bag[i]
        np.testing.assert_array_equal(b.rgb, a.rgb)
        np.testing.assert_array_equal(b.depth_m, a.depth_m)


# ROS /tf ground truth -----------------------------------------------------------------------
def _rot(axis, angle: float) -> np.ndarray:
    """[3, 3] rotation of ``angle`` rad about ``axis``."""
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle)[0]


def _base_at(t: float) -> np.ndarray:
    """world <- base_link at time t: a constant-rate turn about a fixed axis and a straight
    line, so slerp + linear interpolation between any two samples is exact."""
    m = np.eye(4)
    m[:3, :3] = _rot([0.2, 0.3, 1.0], 0.4 + 1.5 * t)
    m[:3, 3] = [0.5 + 0.8 * t, -0.2 + 0.3 * t, 1.0 - 0.1 * t]
    return m


BASE_TO_CAM = np.eye(4)
BASE_TO_CAM[:3, :3] = _rot([1.0, -0.5, 0.2], 1.9)
BASE_TO_CAM[:3, 3] = [0.1, 0.02, 0.3]
CAM = "camera_rgb_optical_frame"


def _tf_samples(raw, step: float = 0.07):
    """world -> base_link samples every ``step`` s from 13 ms before the first frame to past
    the last one (off the frame stamps, so frames are interpolated)."""
    t0 = raw.timestamps[0] - 0.013
    ts = t0 + step * np.arange(int(np.ceil((raw.timestamps[-1] - t0) / step)) + 1)
    return tuple((float(t), "world", "base_link", _base_at(float(t))) for t in ts)


def _rot_err(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_rosbag_tf_chain_is_ground_truth(raw, tmp_path, storage, sgtool_cli):
    tf = _tf_samples(raw)
    assert all(min(abs(t - s[0]) for s in tf) > 1e-3 for t in raw.timestamps)  # interpolated
    path = wr.write_rosbag(tmp_path / ("tf.bag" if storage == "ros1" else "tf"), raw,
                           storage=storage, poses_topic=None, rgb_frame="/" + CAM, tf=tf,
                           tf_static=(("base_link", CAM, BASE_TO_CAM),))  # fmt: skip
    seq = open_sequence(path)
    assert seq.has_poses and seq.pose_source == f"tf world -> {CAM}"
    for i in range(len(seq)):
        want = _base_at(raw.timestamps[i]) @ BASE_TO_CAM
        got = seq[i].c2w
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-6
        assert _rot_err(got, want) < 1e-6
    # the chain is the moving link composed with the static one, not the moving one alone
    assert np.abs(seq[0].c2w[:3, 3] - _base_at(raw.timestamps[0])[:3, 3]).max() > 0.05
    code, out, _ = sgtool_cli("info", path)
    assert code == 0 and f"gt poses    tf world -> {CAM}" in out


def test_rosbag_tf_frames_past_the_last_sample_have_no_pose(raw, tmp_path):
    # samples stop > 50 ms (the hold) before the last frame: some frames held, some without
    tf = tuple(s for s in _tf_samples(raw) if s[0] < raw.timestamps[-1] - 0.06)
    path = wr.write_rosbag(tmp_path / "short.bag", raw, poses_topic=None, rgb_frame=CAM,
                           tf=tf, tf_static=(("base_link", CAM, BASE_TO_CAM),))  # fmt: skip
    seq = open_sequence(path)
    last_tf = tf[-1][0]
    held = [i for i, t in enumerate(raw.timestamps) if 0 < t - last_tf <= 0.05]
    assert held and any(t - last_tf > 0.05 for t in raw.timestamps)
    for i, t in enumerate(raw.timestamps):
        c2w = seq[i].c2w
        if t - last_tf > 0.05:
            assert c2w is None
        else:
            base = _base_at(last_tf) if i in held else _base_at(t)
            np.testing.assert_allclose(c2w, base @ BASE_TO_CAM, atol=1e-6)
    assert seq[len(seq) - 1].c2w is None
    assert any("no world -> camera_rgb_optical_frame transform" in w for w in seq.warnings)


def test_rosbag_tf_broken_chain_gives_no_ground_truth(raw, tmp_path, caplog):
    # the camera hangs off camera_link, which nothing connects to base_link / world
    path = wr.write_rosbag(tmp_path / "broken.bag", raw, poses_topic=None, rgb_frame=CAM,
                           tf=_tf_samples(raw),
                           tf_static=(("camera_link", CAM, BASE_TO_CAM),))  # fmt: skip
    with caplog.at_level("WARNING", logger="sgtool.data.ros_tf"):
        seq = open_sequence(path)
    assert not seq.has_poses and seq.pose_source is None
    assert all(seq[i].c2w is None for i in range(len(seq)))
    assert any("camera_link" in w and "world" in w for w in seq.warnings)
    assert "camera_link" in caplog.text
    # no transform at all to the colour frame
    path = wr.write_rosbag(tmp_path / "nocam.bag", raw, poses_topic=None, rgb_frame=CAM,
                           tf=_tf_samples(raw))  # fmt: skip
    seq = open_sequence(path)
    assert not seq.has_poses
    assert any(f"no transform to the colour camera's frame {CAM}" in w for w in seq.warnings)


def test_rosbag_posestamped_wins_over_tf(raw, tmp_path):
    path = wr.write_rosbag(tmp_path / "both.bag", raw, rgb_frame=CAM, tf=_tf_samples(raw),
                           tf_static=(("base_link", CAM, BASE_TO_CAM),))  # fmt: skip
    seq = open_sequence(path)
    assert seq.pose_source == "topic /camera/pose"
    _check_frames(seq, raw, pose_tol=1e-9)
