"""LoopCloser without a pipeline: the memory guard, snapshots that later calls cannot change,
checkpoint state."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.config import LoopConfig
from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.slam.loop.closer import LoopCloser, database_bytes_estimate
from sgtool.slam.loop.graph import LoopEdge
from sgtool.slam.timing import PhaseTimer

pytest.importorskip("cv2")

CAM = Camera(width=96, height=72, fx=80.0, fy=80.0, cx=48.0, cy=36.0)


def _frame(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.random((9, 12, 3)).repeat(8, 0).repeat(8, 1).astype(np.float32)  # 8 px blocks
    depth = np.full((72, 96), 1.5, dtype=np.float32)
    return rgb, depth


def test_memory_guard_says_so_before_the_run():
    cfg = LoopConfig(enabled=True, max_database_mb=10.0)
    per = database_bytes_estimate(cfg, 1)
    assert 100_000 < per < 200_000  # ~140 KiB a keyframe at the defaults (docs/slam.md)
    assert database_bytes_estimate(cfg, 1000) == 1000 * per
    LoopCloser(cfg, CAM, PhaseTimer(), expected_keyframes=int(10 * 2**20 / per) - 1)
    with pytest.raises(ConfigError, match=r"1000 keyframes would need \d+ MiB.*loop.max_points"):
        LoopCloser(cfg, CAM, PhaseTimer(), expected_keyframes=1000)


def test_frozen_copy_is_independent_and_state_round_trips():
    closer = LoopCloser(LoopConfig(enabled=True), CAM, PhaseTimer())
    for k in range(3):
        e = closer.db.describe(5 * k, *_frame(k), np.eye(4))
        closer.db.add(e)
        closer.graph.add_keyframe(5 * k, np.eye(6))
    snap = closer.frozen()
    closer.db.add(closer.db.describe(15, *_frame(9), np.eye(4)))
    closer.graph.add_keyframe(15, np.eye(6))
    closer.graph.add_loop(LoopEdge(15, 0, np.eye(4), np.eye(6)))
    moved = np.eye(4)
    moved[0, 3] = 0.25
    closer.db.update_poses({5: moved})
    closer.rows.append({"source_kind": "pose", "accepted": True, "pruned": False})
    assert len(snap.db) == 3 and snap.graph.ids == [0, 5, 10] and not snap.graph.loops
    np.testing.assert_array_equal(snap.db[5].c2w, np.eye(4))
    assert snap.rows == [] and closer.counts()["loops_accepted"] == 1

    back = LoopCloser(LoopConfig(enabled=True), CAM, PhaseTimer())
    back.load_state_dict(closer.state_dict())
    assert back.db.ids() == closer.db.ids() and back.graph.ids == closer.graph.ids
    np.testing.assert_array_equal(back.db[5].c2w, moved)
    assert back.rows == closer.rows and len(back.graph.loops) == 1
