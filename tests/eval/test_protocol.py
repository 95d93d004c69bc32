"""`evaluate_run` on a fake run of a synthetic scene: alignment, frame sets, merging, errors."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sgtool.errors import DataError
from sgtool.eval.protocol import NO_LPIPS, align_for_views, evaluate_run, write_metrics
from sgtool.eval.views import load_frame, open_run_sequence, render_view
from sgtool.metrics.image import psnr
from sgtool.run_folder import load_checkpoint_dict, load_run, save_checkpoint


def test_align_for_views_recovers_transform_of_straight_line(world):
    """Centres on a line leave a rotation free; orientations pin it down."""
    rng = np.random.default_rng(0)
    gt = np.tile(np.eye(4), (8, 1, 1))
    for i in range(8):
        gt[i, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        gt[i, :3, 3] = [0.1 * i, 0.0, 0.0]
    est = world @ gt
    np.testing.assert_allclose(align_for_views(est, gt), world, atol=1e-9)


def test_evaluate_fake_run_sets_and_trajectory(synth_scene, tmp_path, make_run):
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    run_dir = tmp_path / "run"
    state = make_run(synth_scene, run_dir, holdout_every=3, noise_cm=1.0)
    res = evaluate_run(run_dir, every=2, novel=True, backend="reference")
    m = res.metrics
    # trajectory: equals evo's APE on the same poses (translation, aligned, no scale)
    gt = np.stack(state["extra"]["gt_c2w"])
    stamps = np.arange(len(gt), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=list(state["c2w"]), timestamps=stamps)
    est.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert m["ate_rmse_cm"] / 100 == pytest.approx(
        ape.get_statistic(evo_metrics.StatisticsType.rmse), abs=1e-6
    )
    assert m["ate_mean_cm"] / 100 == pytest.approx(
        ape.get_statistic(evo_metrics.StatisticsType.mean), abs=1e-6
    )
    # frame sets: held-out frames 3, 6, 9 are evaluated separately, never as tracked frames
    assert m["holdout_eval_frames"] == [3, 6, 9]
    assert m["eval_frames"] == [0, 2, 4, 8]
    assert m["novel_eval_frames"] == [0, 1] and m["novel_views"] == 2
    assert not set(state["keyframes"]) & {3, 6, 9}
    # semantic numbers are percentages with absent classes listed and excluded
    for p in ("", "holdout_", "novel_"):
        assert 0 < m[p + "miou"] <= 100 and 0 < m[p + "miou_per_frame"] <= 100
        assert set(m[p + "classes_absent"]).isdisjoint(m[p + "per_class_iou"])
    assert m["lpips"] is None and m["eval"]["lpips"] == NO_LPIPS
    # held-out views of a map built from nearby frames are about as good as tracked ones
    assert abs(m["holdout_psnr_db"] - m["psnr_db"]) < 2.0
    assert m["psnr_db"] > 15.0
    assert res.samples and res.trajectory["err_cm"].shape == (10,)


def test_holdout_view_is_rendered_at_the_aligned_gt_pose(synth_scene, tmp_path, make_run, world):
    """With exact poses (est = WORLD @ gt), a held-out frame must render at est = WORLD @ gt."""
    run_dir = tmp_path / "run"
    make_run(synth_scene, run_dir, holdout_every=4, noise_cm=0.0)
    res = evaluate_run(run_dir, every=3, backend="reference")
    run = load_run(run_dir)
    seq, dc, src = open_run_sequence(run)
    for i in (4, 8):
        frame = load_frame(seq, src[i], dc)
        view = render_view(run, world @ frame.gt_c2w, backend="reference")
        expected = psnr(view.rgb, frame.rgb.numpy(), mask=frame.depth.numpy() > 0)
        assert res.per_frame["frames"]["holdout"][str(i)]["psnr_db"] == pytest.approx(
            expected, abs=1e-6
        )


def test_write_metrics_keeps_existing_keys(fake_run):
    (fake_run / "metrics.json").write_text(json.dumps({"seconds": 12.5, "psnr_db": -1.0}))
    res = evaluate_run(fake_run, every=5, backend="reference", num_samples=0)
    write_metrics(fake_run, res)
    m = json.loads((fake_run / "metrics.json").read_text())
    assert m["seconds"] == 12.5
    assert m["psnr_db"] == pytest.approx(res.metrics["psnr_db"]) and m["psnr_db"] > 0
    assert m["eval"]["every"] == 5 and m["eval"]["holdout_frames"] == [3, 6, 9]


def test_lpips_from_env_weights(fake_run, tmp_path, monkeypatch, lpips_state):
    path = tmp_path / "alex.pth"
    torch.save(lpips_state(), path)
    monkeypatch.setenv("SGTOOL_LPIPS_WEIGHTS", str(path))
    m = evaluate_run(fake_run, every=5, backend="reference", num_samples=0).metrics
    assert m["lpips"] is not None and 0 < m["lpips"] < 10
    assert m["eval"]["lpips"] == str(path)


def test_camera_mismatch_and_missing_novel_are_user_errors(fake_run):
    ck = load_checkpoint_dict(fake_run)
    bad = copy.deepcopy(ck)
    bad["camera"]["fx"] *= 1.1
    save_checkpoint(fake_run, bad)
    with pytest.raises(DataError, match="differs from the run's"):
        evaluate_run(fake_run, backend="reference")
    ck["sequence"]["path"] = str(fake_run / "nowhere")
    save_checkpoint(fake_run, ck)
    with pytest.raises(DataError, match="not found"):
        evaluate_run(fake_run, backend="reference")


def test_missing_novel_folder_is_user_error(synth_scene, tmp_path, make_run):
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(synth_scene, scene, ignore=shutil.ignore_patterns("novel"))
    make_run(scene, tmp_path / "run")
    with pytest.raises(DataError, match="sgtool synth OUT --novel N"):
        evaluate_run(tmp_path / "run", novel=True, backend="reference")


def test_novel_views_with_another_camera_are_user_errors(synth_scene, tmp_path, make_run):
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(synth_scene, scene)
    cam_file = scene / "novel" / "cam_params.json"
    cam = json.loads(cam_file.read_text())
    cam["camera"]["fx"] *= 1.5
    cam_file.write_text(json.dumps(cam))
    make_run(scene, tmp_path / "run")
    with pytest.raises(DataError, match="novel views' camera"):
        evaluate_run(tmp_path / "run", novel=True, backend="reference")


def test_covered_pixels_are_scored_apart():
    """Half the view is outside the map (silhouette 0) and wrongly labelled there: miou counts
    it, miou_covered does not, coverage says how much was covered."""
    from types import SimpleNamespace

    from sgtool.eval.protocol import _frame_metrics, _SetAccumulator

    h, w = 12, 16
    truth = np.zeros((h, w), dtype=np.int64)
    truth[:, w // 4 : w // 2] = 1
    truth[:, w // 2 :] = 2
    labels = truth.copy()
    labels[:, w // 2 :] = 0  # the uncovered half: all wrong
    sil = np.ones((h, w), dtype=np.float32)
    sil[:, w // 2 :] = 0.3
    rgb = np.full((h, w, 3), 0.5, dtype=np.float32)
    view = SimpleNamespace(rgb=rgb, depth=np.ones((h, w), np.float32), silhouette=sil,
                           labels=labels)  # fmt: skip
    frame = SimpleNamespace(rgb=torch.from_numpy(rgb), depth=torch.ones(h, w),
                            truth_labels=torch.from_numpy(truth))  # fmt: skip
    acc = _SetAccumulator(3)
    labels_2d = truth.copy()
    labels_2d[:, : w // 4] = 1  # class 0 lost to class 1 ...
    labels_2d[0, 0] = -1  # ... but one void pixel, counted as class 0 (as slam's metrics do)
    rec = _frame_metrics(view, frame, acc, None, labels_2d)
    assert rec["coverage"] == pytest.approx(50.0)
    out = acc.summary("novel_", ["a", "b", "c"])
    # all pixels: class 0 IoU 4/12, class 1 1, class 2 0 -> 44.44; covered: two right classes
    assert out["novel_miou"] == pytest.approx(100 * (4 / 12 + 1 + 0) / 3)
    assert out["novel_miou_covered"] == pytest.approx(100.0)
    assert out["novel_coverage"] == pytest.approx(50.0)
    # 2D labels on the same pixels: IoU 1/48 (class 0), 48/95 (class 1), 1 (class 2)
    assert out["novel_miou_2d_input"] == pytest.approx(100 * (1 / 48 + 48 / 95 + 1) / 3)
