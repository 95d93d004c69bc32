"""SlamState: the snapshot a frame can be undone to, and the checkpoint record."""

from __future__ import annotations

import numpy as np
import torch

from sgtool.map.gaussian_map import GaussianMap
from sgtool.slam.keyframes import Keyframe
from sgtool.slam.state import FrameStats, SlamState


def _state() -> SlamState:
    g = GaussianMap.from_points(torch.zeros(3, 3), torch.full((3,), 0.1), torch.rand(3, 3),
                                torch.zeros(3, 2), 0.5)  # fmt: skip
    rgb, depth, feat = torch.zeros(2, 2, 3), torch.ones(2, 2), torch.zeros(2, 2, 2)
    kf = Keyframe(0, torch.eye(4), rgb, depth, None, feat)
    return SlamState(
        gmap=g, classifier=torch.nn.Linear(2, 3), initialised=True, poses=[np.eye(4)],
        timestamps=[0.0], gt_poses=[None], keyframes=[kf], stats=[FrameStats(0)],
        track_losses=[0.1], scene_radius=1.0, elapsed=0.5, next_frame=1,
    )  # fmt: skip


def test_restore_undoes_everything_a_step_changes():
    s = _state()
    clf = s.classifier
    w0 = clf.weight.detach().clone()
    snap = s.snapshot()
    # what a step (mapping, BA, bookkeeping) does
    s.gmap.params["rgb"].add_(1.0)
    s.gmap.append(s.gmap.detached())
    with torch.no_grad():
        clf.weight.add_(1.0)
    s.keyframes[0].c2w[0, 3] = 0.5  # BA moves keyframe poses in place
    s.poses[0][1, 3] = 0.25
    s.poses.append(np.eye(4))
    s.timestamps.append(1.0)
    s.stats.append(FrameStats(1))
    s.track_losses.append(0.2)
    s.scene_radius, s.ba_seconds, s.elapsed, s.next_frame = 2.0, 1.0, 1.5, 2
    s.restore(snap)
    assert s.classifier is clf and torch.equal(clf.weight, w0)  # same module, old weights
    assert len(s.gmap) == 3 and float(s.gmap.params["rgb"].max()) <= 1.0
    assert float(s.keyframes[0].c2w[0, 3]) == 0.0 and s.keyframes[0].rgb.shape == (2, 2, 3)
    np.testing.assert_array_equal(np.stack(s.poses), np.eye(4)[None])
    assert s.timestamps == [0.0] and [f.index for f in s.stats] == [0]
    assert s.track_losses == [0.1] and s.next_frame == 1
    assert (s.scene_radius, s.ba_seconds, s.elapsed) == (1.0, 0.0, 0.5)


def test_record_and_restore_record_round_trip():
    s = _state()
    rec = s.record([0, 2], "dense", "gt", torch.eye(3), seed=7)
    assert rec.holdout == [0] and rec.backend == "dense" and rec.rng["seed"] == 7
    assert rec.frame_stats[0]["index"] == 0 and rec.elapsed_s == 0.5
    assert torch.equal(rec.keyframe_c2w[0], torch.eye(4))
    t = SlamState(gmap=GaussianMap.empty(2), classifier=None)
    t.restore_record(rec, np.stack(s.poses), s.timestamps)
    assert t.stats == s.stats and t.track_losses == s.track_losses
    assert (t.scene_radius, t.elapsed, t.initialised) == (1.0, 0.5, True)
    np.testing.assert_array_equal(np.stack(t.poses), np.stack(s.poses))
