"""Loop candidates by appearance and by pose (sgtool.slam.loop.retrieval)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

if "loop_scene" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "loop_scene", Path(__file__).with_name("loop_scene.py")
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["loop_scene"] = _mod
    _spec.loader.exec_module(_mod)
loop_scene = sys.modules["loop_scene"]


from sgtool.slam.loop.retrieval import (  # noqa: E402
    appearance_candidates,
    covisibility,
    pose_candidates,
    recent_ids,
)


def _revisit(kf_id: int, error_m: float = 0.3, true_pose: bool = False):
    """A new view of keyframe kf_id (8 cm, 6 deg away), believed 30 cm off."""
    _, _, poses = loop_scene.scene()
    true_c2w = loop_scene.moved(poses[kf_id], (0.05, 0.02, -0.06), 6.0)
    believed = true_c2w.copy()
    believed[:3, 3] += [error_m, 0.0, 0.0]
    rgb, depth = loop_scene.render(true_c2w)
    return rgb, depth, true_c2w if true_pose else believed


def test_appearance_finds_the_revisit_despite_drift():
    db = loop_scene.keyframe_database()
    for kf in (30, 80, 140):
        rgb, depth, true_c2w = _revisit(kf, true_pose=True)
        query = db.describe(500 + kf, rgb, depth, true_c2w)
        overlapping = {i for i in db.ids() if covisibility(db, query, db[i]) >= 0.5}
        query.c2w = true_c2w.copy()
        query.c2w[:3, 3] += [0.3, 0.0, 0.0]  # 30 cm of drift
        found = appearance_candidates(db, query, exclude_ids=set(), top_k=3)
        assert kf in [c.kf_id for c in found] and found[0].source == "appearance", found
        assert {c.kf_id for c in found} <= overlapping, (found, overlapping)
        assert len(overlapping) <= 10  # the other 10+ keyframes are distractors
        # poses are ignored: an unknown pose gives the same answer
        query.c2w = None
        assert appearance_candidates(db, query, exclude_ids=set(), top_k=3) == found
        # an excluded keyframe is never returned
        rest = appearance_candidates(db, query, exclude_ids={kf}, top_k=20, min_score=0.0)
        assert kf not in [c.kf_id for c in rest] and len(rest) == 19


def test_pose_candidates_follow_the_believed_pose():
    db = loop_scene.keyframe_database()
    rgb, depth, believed = _revisit(80, error_m=0.0)
    query = db.describe(580, rgb, depth, believed)
    found = pose_candidates(db, query, exclude_ids=set(), top_k=3)
    assert 80 in [c.kf_id for c in found] and all(c.source == "pose" for c in found)
    assert all(c.score >= 0.3 for c in found) and 0 not in [c.kf_id for c in found]
    # 30 cm of drift along x moves the believed pose out of a 20 cm radius
    query.c2w = _revisit(80)[2]
    assert 80 not in [
        c.kf_id for c in pose_candidates(db, query, exclude_ids=set(), max_distance_m=0.2)
    ]
    query.c2w = None
    assert pose_candidates(db, query, exclude_ids=set()) == []


def test_covisibility_and_recent_ids():
    db = loop_scene.keyframe_database()
    assert covisibility(db, db[50], db[50]) == 1.0
    far = covisibility(db, db[0], db[100])
    assert 0.0 <= far < covisibility(db, db[0], db[10])
    assert recent_ids(db, 50, 2) == {30, 40, 50}
    assert recent_ids(db, 999, 3) == {170, 180, 190, 999}
