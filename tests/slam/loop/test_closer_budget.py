"""What the loop closer spends on a keyframe: verification stops after ``loop.max_accepted``
accepted loops, and loops the trajectory already satisfies wait for a later solve."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

pytest.importorskip("open3d")
pytest.importorskip("cv2")

if "loop_scene" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "loop_scene", Path(__file__).parents[1] / "loop_scene.py"
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["loop_scene"] = _mod
    _spec.loader.exec_module(_mod)
loop_scene = sys.modules["loop_scene"]

from sgtool.config import LoopConfig  # noqa: E402
from sgtool.map.gaussian_map import GaussianMap  # noqa: E402
from sgtool.slam.loop.closer import LoopCloser  # noqa: E402
from sgtool.slam.timing import PhaseTimer  # noqa: E402

FIRST = list(range(0, 100, 10))  # first-lap keyframes: frames 0, 10, ..., 90
REVISIT = 200  # frame 200 + k views the place of frame k again (second lap)


def _closer(**kw) -> tuple[LoopCloser, SimpleNamespace]:
    """A closer over a stand-in pipeline (poses, an empty map; no mapping after a
    correction, no duplicate removal)."""
    _, camera, path = loop_scene.scene()
    cfg = LoopConfig(
        enabled=True, exclude_recent=3, correction_iterations=0, merge_distance_factor=0.0, **kw
    )
    poses = [path[i % len(path)].copy() for i in range(REVISIT + 100)]
    pipe = SimpleNamespace(
        poses=poses, keyframes=[], ba_frames=[], gmap=GaussianMap.empty(), next_frame=0
    )
    return LoopCloser(cfg, camera, PhaseTimer(), seed=0), pipe


def _frame(index: int, c2w: np.ndarray) -> SimpleNamespace:
    rgb, depth = loop_scene.render(c2w)
    return SimpleNamespace(index=index, rgb=torch.from_numpy(rgb), depth=torch.from_numpy(depth))


def _run(closer: LoopCloser, pipe, revisit_error_m: float = 0.0) -> None:
    """First-lap keyframes, then two revisits of frame 0's and 10's views (8 cm, 6 deg
    away), believed ``revisit_error_m`` off along x."""
    _, _, path = loop_scene.scene()
    for i in FIRST:
        closer.on_keyframe(pipe, _frame(i, path[i]))
    for k in (0, 10):
        true_c2w = loop_scene.moved(path[k], (0.05, 0.02, -0.06), 6.0)
        believed = true_c2w.copy()
        believed[:3, 3] += [revisit_error_m, 0.0, 0.0]
        pipe.poses[REVISIT + k] = believed
        closer.on_keyframe(pipe, _frame(REVISIT + k, true_c2w))


@pytest.mark.slow
def test_verification_stops_after_max_accepted_loops():
    full, pipe_full = _closer(max_accepted=0)
    _run(full, pipe_full)
    capped, pipe_capped = _closer(max_accepted=1)
    _run(capped, pipe_capped)
    for src in (REVISIT, REVISIT + 10):
        rows_full = [r for r in full.rows if r["source"] == src]
        rows = [r for r in capped.rows if r["source"] == src]
        assert sum(r["accepted"] for r in rows_full) >= 2, rows_full  # more were there
        assert sum(r["accepted"] for r in rows) == 1, rows
        assert rows[-1]["accepted"]  # nothing verified after the accepted one
        assert rows == rows_full[: len(rows)]  # the same candidates, in the same order
    # with the true poses every loop agrees with the trajectory: no solve, no correction
    assert full.solves == capped.solves == 0
    assert len(full.graph.active_loops) >= 4 and len(capped.graph.active_loops) == 2


@pytest.mark.slow
def test_a_loop_the_trajectory_disagrees_with_is_solved_and_corrects_it():
    closer, pipe = _closer(max_accepted=1)
    _, _, path = loop_scene.scene()
    _run(closer, pipe, revisit_error_m=0.05)
    assert closer.solves >= 1 and closer.corrections >= 1
    true_c2w = loop_scene.moved(path[10], (0.05, 0.02, -0.06), 6.0)
    # the revisit's believed pose (5 cm off) is pulled towards the truth
    err = np.linalg.norm(pipe.poses[REVISIT + 10][:3, 3] - true_c2w[:3, 3])
    assert err < 0.03, err
    assert closer._disagreement_m(pipe, closer.graph.active_loops[-1]) < 0.02
