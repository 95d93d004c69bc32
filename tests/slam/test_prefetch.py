"""The read-ahead thread (data.prefetch): the same bytes as the sequential loop, the same
errors on the same frames, the speculative odometry used when its inputs hold and redone when
they do not."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

import sgtool.slam.odometry as odometry
from sgtool.config import load_config
from sgtool.errors import DataError
from sgtool.slam.pipeline import SlamPipeline
from sgtool.slam.prefetch import OdometryKey, Prefetcher

_spec = importlib.util.spec_from_file_location(
    "box_scene", Path(__file__).with_name("box_scene.py")
)
box_scene = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("box_scene", box_scene)
_spec.loader.exec_module(box_scene)

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"

TINY = [
    "device=cpu",
    "render.backend=reference",
    "data.downscale=1.0",
    "mapping.iterations=3",
    "mapping.first_iterations=8",
    "keyframes.every=2",
    "checkpoint.every=0",
    "tracking.odometry=previous",
    "tracking.start=odometry",
    "tracking.iterations=2",
]
# odometry images at their own size (read ahead as a task of their own)
RESIZED = ["tracking.odometry_downscale=2.0", "tracking.odometry_method=point_to_plane,hybrid"]
# the reference stays frame 0 for frames 1-2, then frame 3 (a reference that is not frame i)
REFERENCE = ["tracking.odometry_reference_every=3"]


class _BadFrame(box_scene.BoxSequence):
    """A box sequence whose frame ``bad`` cannot be read (as a corrupt file)."""

    def __init__(self, bad: int, **kw):
        super().__init__(**kw)
        self.unreadable = bad

    def __getitem__(self, i):
        if i == self.unreadable:
            raise DataError(f"cannot read colour image frame{i}.png; the file is corrupt")
        return super().__getitem__(i)


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def odometry_threads(monkeypatch):
    """Counts rgbd_odometry calls by thread: {"main": n, "prefetch": n}."""
    calls = {"main": 0, "prefetch": 0}
    real = odometry.rgbd_odometry

    def counted(*a, **k):
        who = (
            "prefetch" if threading.current_thread().name.startswith("sgtool-prefetch") else "main"
        )
        calls[who] += 1
        return real(*a, **k)

    monkeypatch.setattr(odometry, "rgbd_odometry", counted)
    return calls


def _run(prefetch: bool, extra=(), n=6, seq=None, **kw) -> SlamPipeline:
    seq = seq or box_scene.BoxSequence(n=n, width=32, height=24, **kw)
    cfg = load_config(None, [*TINY, *extra, f"data.prefetch={str(prefetch).lower()}"])
    p = SlamPipeline(cfg, seq)
    p.run()
    return p


def _assert_same(a: SlamPipeline, b: SlamPipeline) -> None:
    np.testing.assert_array_equal(np.stack(a.poses), np.stack(b.poses))
    assert a.gmap.params.keys() == b.gmap.params.keys()
    for k in a.gmap.params:
        assert torch.equal(a.gmap.params[k], b.gmap.params[k]), k
    if a.classifier is not None:
        assert torch.equal(a.classifier.weight, b.classifier.weight)
    assert [s.track_start for s in a.stats] == [s.track_start for s in b.stats]
    assert [s.odometry_fitness for s in a.stats] == [s.odometry_fitness for s in b.stats]


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra,kw",
    [([], {}), (RESIZED, {}), (REFERENCE, {}), ([], {"bad_frames": (2,)})],
    ids=["previous", "resized", "reference-every-3", "skipped-frame"],
)
def test_prefetch_gives_the_same_bytes_and_uses_the_speculation(
    one_thread, odometry_threads, extra, kw
):
    off = _run(False, extra, **kw)
    assert odometry_threads["prefetch"] == 0
    sequential = odometry_threads["main"]
    assert sequential >= 4  # frames 1-5 (less a skipped one), once per method
    odometry_threads["main"] = 0
    on = _run(True, extra, **kw)
    _assert_same(on, off)
    # no pose moved between a frame's speculation and its use: all odometry ran ahead
    assert odometry_threads["main"] == 0
    assert odometry_threads["prefetch"] >= sequential


@pytest.mark.slow
def test_speculation_invalidated_by_a_moved_pose_is_redone(one_thread, odometry_threads):
    """A pose moved after frame i's step (as a loop closure or BA moves them) changes frame
    i+1's initial guess: the odometry speculated with the old guess is not used."""

    def correct(pipe, st):  # after frame 3: 1 mm along x
        if st.index == 3:
            pipe.poses[3] = pipe.poses[3].copy()
            pipe.poses[3][0, 3] += 0.001

    runs = []
    for prefetch in (False, True):
        seq = box_scene.BoxSequence(n=6, width=32, height=24)
        p = SlamPipeline(load_config(None, [*TINY, f"data.prefetch={str(prefetch).lower()}"]), seq)
        odometry_threads["main"] = 0
        p.run(on_frame=correct)
        runs.append(p)
    _assert_same(*runs)
    assert odometry_threads["main"] == 1  # frame 4's, again in place; frames 1-3 and 5 ahead


@pytest.mark.slow
@pytest.mark.parametrize("prefetch", [True, False])
def test_unreadable_frame_raises_on_its_own_frame(one_thread, prefetch):
    ref = _run(False, n=3)
    seq = _BadFrame(3, n=6, width=32, height=24)
    cfg = load_config(None, [*TINY, f"data.prefetch={str(prefetch).lower()}"])
    p = SlamPipeline(cfg, seq)
    with pytest.raises(DataError, match=r"^cannot read colour image frame3\.png; the file is"):
        p.run()
    assert p.next_frame == 3 and len(p.poses) == 3
    np.testing.assert_array_equal(np.stack(p.poses), np.stack(ref.poses))
    assert p._prefetch is None  # the thread is gone


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "tum_fr1_xyz").is_dir(), reason="../shared/data/tum_fr1_xyz absent")
def test_prefetch_on_real_frames_is_byte_identical(one_thread, odometry_threads):
    """The tum recipe (odometry at 320x240 from a reopened sequence, loop closure on)."""
    from sgtool.slam.frames import open_slam_sequence

    runs = []
    for prefetch in (False, True):
        cfg = load_config("tum", ["device=cpu", "data.max_frames=6", "mapping.iterations=5",
                                  f"data.prefetch={str(prefetch).lower()}"])  # fmt: skip
        seq = open_slam_sequence(DATA / "tum_fr1_xyz", None, cfg.data)
        p = SlamPipeline(cfg, seq)
        p.run()
        runs.append(p)
        if not prefetch:
            odometry_threads["main"] = 0
    _assert_same(*runs)
    assert odometry_threads["main"] == 0 and odometry_threads["prefetch"] == 5


def test_prefetcher_runs_in_order_and_raises_where_taken():
    pf = Prefetcher()
    order = []
    try:
        pf.submit("a", order.append, 1)
        pf.submit("b", lambda: 1 / 0)
        pf.submit("c", order.append, 2)
        assert pf.call(len, order) == 2  # after everything queued before it
        assert order == [1, 2]
        with pytest.raises(ZeroDivisionError):
            pf.take("b").result()
        assert pf.take("b") is None and pf.take("missing") is None
        assert pf.call(lambda: pf.call(lambda: 7)) == 7  # from the worker: no deadlock
    finally:
        pf.close()


def test_odometry_key_is_exact_in_the_guess():
    init = np.eye(4)
    nudged = init.copy()
    nudged[0, 3] = np.nextafter(0.0, 1.0)
    assert OdometryKey.of(3, 2, "hybrid", init) == OdometryKey.of(3, 2, "hybrid", init.copy())
    assert OdometryKey.of(3, 2, "hybrid", init) != OdometryKey.of(3, 2, "hybrid", nudged)
    assert OdometryKey.of(3, 2, "hybrid", init) != OdometryKey.of(3, 1, "hybrid", init)
