"""Keyframe database and bag of binary words (sgtool.slam.loop.database / .vocabulary)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

if "loop_scene" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "loop_scene", Path(__file__).with_name("loop_scene.py")
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["loop_scene"] = _mod
    _spec.loader.exec_module(_mod)
loop_scene = sys.modules["loop_scene"]

from sgtool.slam.loop.database import KeyframeDatabase, KeyframeEntry  # noqa: E402
from sgtool.slam.loop.vocabulary import BinaryVocabulary  # noqa: E402


def _assert_same_entry(a: KeyframeEntry, b: KeyframeEntry) -> None:
    da, db_ = a.to_dict(), b.to_dict()
    assert da.keys() == db_.keys()
    for k, v in da.items():
        if isinstance(v, np.ndarray):
            assert v.dtype == db_[k].dtype and np.array_equal(v, db_[k], equal_nan=True), k
        else:
            assert v == db_[k], k


def test_k_majority_recovers_clusters():
    rng = np.random.default_rng(0)
    centres = rng.integers(0, 256, size=(8, 32), dtype=np.uint8)
    bits = np.unpackbits(centres, axis=1)
    desc = []
    for c in range(8):
        for _ in range(40):
            b = bits[c].copy()
            flip = rng.choice(256, size=6, replace=False)  # 6 of 256 bits differ
            b[flip] ^= 1
            desc.append(np.packbits(b))
    desc = np.array(desc)
    voc = BinaryVocabulary.learn(desc, 8, seed=0)
    words = voc.quantize(desc).reshape(8, 40)
    # every cluster maps to one word, and the clusters to distinct words
    assert all(len(set(row)) == 1 for row in words.tolist())
    assert len(set(words[:, 0].tolist())) == 8
    # majority voting recovers the centres exactly (6 random flips out of 40 members)
    assert np.array_equal(np.sort(voc.words, axis=0), np.sort(centres, axis=0))
    again = BinaryVocabulary.learn(desc[::-1].copy(), 8, seed=0)
    assert np.array_equal(again.words, voc.words)  # independent of descriptor order


def test_describe_contents_and_memory():
    db = loop_scene.keyframe_database()
    e = db[50]
    assert e.points.dtype == np.float32 and e.points.shape[1] == 3
    assert 1000 < len(e.points) <= db.max_points
    n = np.linalg.norm(e.normals, axis=1)
    assert np.allclose(n, 1.0, atol=1e-4)
    assert ((e.normals * e.points).sum(axis=1) <= 1e-6).all()  # normals face the camera
    assert e.colors.min() >= 0 and e.colors.max() <= 1
    assert e.descriptors.shape == (len(e.keypoints), 32) and e.descriptors.dtype == np.uint8
    assert 100 <= e.num_valid_keypoints <= db.num_features
    # keypoint depth agrees with the rendered depth image at the keypoint
    _, depth = loop_scene.render(e.c2w)
    ok = np.isfinite(e.keypoint_xyz[:, 2])
    xi, yi = np.rint(e.keypoints[ok]).astype(int).T
    assert np.allclose(e.keypoint_xyz[ok, 2], depth[yi, xi], atol=1e-6)
    assert len(e.words) == len(e.descriptors) and e.vocab_version == db.vocab_version
    assert 50_000 < e.nbytes() < 200_000  # ~100 kB per keyframe at 160x120
    assert db.nbytes() >= sum(db[i].nbytes() for i in db.ids())
    assert len(db) == 20 and 0 in db and 5 not in db and db.ids() == list(range(0, 200, 10))
    with pytest.raises(KeyError):
        db[5]


def test_describe_is_deterministic_and_checks_shapes():
    _, camera, poses = loop_scene.scene()
    rgb, depth = loop_scene.render(poses[30])
    a = KeyframeDatabase(camera).describe(3, rgb, depth, poses[30])
    b = KeyframeDatabase(camera).describe(3, rgb.copy(), depth.copy(), poses[30])
    _assert_same_entry(a, b)
    with pytest.raises(ValueError, match="describe expects"):
        KeyframeDatabase(camera).describe(3, rgb[:-1], depth[:-1], poses[30])
    unknown = KeyframeDatabase(camera).describe(3, rgb, depth, None)  # relocalisation query
    assert unknown.c2w is None and np.array_equal(unknown.descriptors, a.descriptors)


def test_state_dict_round_trip_is_exact():
    db = loop_scene.keyframe_database()
    copy = KeyframeDatabase.from_state_dict(db.state_dict(), db.camera)
    assert copy.ids() == db.ids() and copy.params() == db.params()
    for i in db.ids():
        _assert_same_entry(db[i], copy[i])
    assert np.array_equal(copy.vocabulary.words, db.vocabulary.words)
    q = db[70]
    assert np.array_equal(db.appearance_scores(q)[1], copy.appearance_scores(q)[1])
    # both continue identically, across a vocabulary relearn (at 32 keyframes)
    _, camera, poses = loop_scene.scene()
    for k in range(12):
        c2w = loop_scene.moved(poses[5 + 10 * k], (0.02, 0.0, 0.0), 3.0)
        rgb, depth = loop_scene.render(c2w)
        e = db.describe(1000 + k, rgb, depth, c2w)
        db.add(e)
        copy.add(KeyframeEntry.from_dict(e.to_dict()))
    assert db.vocab_version == copy.vocab_version == 5  # learnt at 1, 2, 4, 8, 16, 32
    a, b = db.state_dict(), copy.state_dict()
    assert np.array_equal(a["vocabulary"], b["vocabulary"])
    for ea, eb in zip(a["entries"], b["entries"], strict=True):
        _assert_same_entry(KeyframeEntry.from_dict(ea), KeyframeEntry.from_dict(eb))
    assert np.array_equal(db.appearance_scores(q)[1], copy.appearance_scores(q)[1])


def test_update_poses_and_duplicate_ids():
    db = loop_scene.keyframe_database()
    new = np.eye(4)
    new[:3, 3] = [1.0, 2.0, 3.0]
    db.update_poses({40: new})
    assert np.array_equal(db[40].c2w, new) and db[40].c2w is not new
    with pytest.raises(KeyError):
        db.update_poses({41: new})
    with pytest.raises(ValueError, match="already"):
        db.add(KeyframeEntry.from_dict(db[40].to_dict()))
