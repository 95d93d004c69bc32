"""Loop closure inside the SLAM pipeline: no change without a loop, a drifting two-lap run
corrected (trajectory and Gaussians), exact resume across an accepted loop, a kidnap."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgtool.config import load_config
from sgtool.data import open_sequence
from sgtool.metrics.trajectory import ate, ate_errors
from sgtool.run_folder import load_checkpoint_dict
from sgtool.slam.pipeline import SlamPipeline

pytest.importorskip("open3d")
pytest.importorskip("cv2")

#: (BA off: the synthetic recipe turns it on since issue 29; these runs measure loop closure)
BASE = ["device=cpu", "data.downscale=1.0", "checkpoint.every=0", "eval.every=1000",
        "ba.enabled=false"]  # fmt: skip
#: drift injected on every tracking guess (a heading / height bias plus jitter), stronger than
#: docs/slam.md's 600-frame setting (0.0005 / 0.03) since this run is 100 frames long
DRIFT = ["tracking.odometry_noise_m=0.002", "tracking.odometry_noise_deg=0.15"]
LAP_FRAMES = 60  # two laps of 60 frames at 160x120 (4 cm, ~3 deg per frame)
RUN_FRAMES = 100  # the second lap's first 40 frames revisit the first lap


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _scene(path, width=160, height=120, **kw):
    from sgtool.synth import SynthConfig, write_scene

    write_scene(path, SynthConfig(width=width, height=height, seed=0, **kw))
    return open_sequence(path, None)


def _run(seq, extra: list[str], frames: int = RUN_FRAMES) -> SlamPipeline:
    p = SlamPipeline(load_config("synthetic", BASE + [f"data.max_frames={frames}"] + extra), seq)
    p.run(None)
    return p


def _ate_cm(p: SlamPipeline, idx=None) -> float:
    est, gt = p.estimated_c2w(), np.stack(p.gt_poses)
    idx = list(range(len(est))) if idx is None else idx
    return ate(est[idx], gt[idx])["rmse_cm"]


@pytest.mark.slow
def test_no_accepted_loop_changes_nothing(tmp_path, one_thread):
    """Candidates are described, retrieved and verified, none accepted: the trajectory and the
    map are bit for bit those of the run without loop closure."""
    seq = _scene(tmp_path / "S", width=96, height=72, frames=12)
    small = ["data.max_frames=12", "keyframes.every=2"]
    base = SlamPipeline(load_config("synthetic", BASE + small), seq)
    base.run(None)
    reject = ["loop.enabled=true", "loop.exclude_recent=2", "loop.min_inliers=1000000"]
    loop = SlamPipeline(load_config("synthetic", BASE + small + reject), seq)
    loop.run(None)
    counts = loop.loop.counts()
    assert counts["loops_tested"] > 0 and counts["loops_accepted"] == 0
    assert len(loop.loop.db) == len(loop.keyframes) == len(base.keyframes)
    np.testing.assert_array_equal(loop.estimated_c2w(), base.estimated_c2w())
    for k in base.gmap.params:
        assert torch.equal(loop.gmap.params[k], base.gmap.params[k]), k
    assert torch.equal(loop.gmap.anchors, base.gmap.anchors)
    assert int(base.gmap.anchors.min()) >= 0  # every Gaussian knows its birth frame


@pytest.fixture(scope="module")
def two_laps(tmp_path_factory):
    """The drifting two-lap scene run with and without loop closure."""
    seq = _scene(tmp_path_factory.mktemp("laps") / "S", frames=2 * LAP_FRAMES, laps=2)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        moves = []
        import sgtool.slam.loop.closer as closer_mod

        orig = closer_mod.move_gaussians

        def recording(gmap, deltas):  # the map before / after each correction
            before = (gmap.means.detach().clone(), gmap.anchors.clone())
            moved = orig(gmap, deltas)
            moves.append((before, gmap.means.detach().clone(), deltas.copy(), moved))
            return moved

        closer_mod.move_gaussians = recording
        try:
            with_loop = _run(seq, DRIFT + ["loop.enabled=true"])
        finally:
            closer_mod.move_gaussians = orig
        without = _run(seq, DRIFT)
    finally:
        torch.set_num_threads(n)
    return seq, with_loop, without, moves


@pytest.mark.slow
def test_two_laps_with_drift_loops_are_closed_and_the_map_moves(two_laps):
    seq, with_loop, without, moves = two_laps
    c = with_loop.loop.counts()
    assert c["loops_accepted"] >= 3 and c["loop_corrections"] >= 1, c
    # every accepted loop joins a second-lap keyframe to the first lap's view of that place
    for r in with_loop.loop.rows:
        if r["accepted"]:
            assert r["source"] >= LAP_FRAMES and abs(r["source"] - LAP_FRAMES - r["target"]) <= 15
    # measured 1.04 vs 1.33 cm (the rest of the error is the first lap's own)
    assert _ate_cm(with_loop) < 0.9 * _ate_cm(without), (_ate_cm(with_loop), _ate_cm(without))
    # the revisits agree with the first lap: relative pose of every accepted loop pair
    gt = np.stack(with_loop.gt_poses)

    def pair_error_m(p):
        est = p.estimated_c2w()
        errs = []
        for e in with_loop.loop.graph.active_loops:
            rel = np.linalg.inv(est[e.target]) @ est[e.source]
            rel_gt = np.linalg.inv(gt[e.target]) @ gt[e.source]
            errs.append(np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]))
        return float(np.mean(errs))

    assert pair_error_m(with_loop) < 0.01  # measured 0.3 cm
    assert pair_error_m(with_loop) < 0.5 * pair_error_m(without), (
        pair_error_m(with_loop),
        pair_error_m(without),
    )
    # Gaussians moved rigidly with their anchor frame's correction
    (means0, anchors0), means1, deltas, moved = moves[0]
    assert moved > 1000
    d = torch.from_numpy(deltas[anchors0.clamp(0, len(deltas) - 1).numpy()])  # [N, 4, 4]
    want = (d[:, :3, :3] @ means0.double()[:, :, None])[..., 0] + d[:, :3, 3]
    assert float((means1.double() - want).abs().max()) < 1e-5
    assert float((means1 - means0).norm(dim=1).max()) > 0.005  # by more than 5 mm somewhere
    # the loop edges are in the graph, the trajectory's keyframes are the graph's nodes
    assert with_loop.loop.graph.ids == [kf.frame_index for kf in with_loop.keyframes]
    assert with_loop.loop.graph.active_loops


@pytest.mark.slow
def test_resume_across_an_accepted_loop_is_exact(two_laps, tmp_path, one_thread):
    seq, ref, _, _ = two_laps
    first = min(r["source"] for r in ref.loop.rows if r["accepted"])
    stop = first + 6  # after the first accepted loop (and its correction)
    cfg = load_config("synthetic", BASE + [f"data.max_frames={RUN_FRAMES}"] + DRIFT
                      + ["loop.enabled=true"])  # fmt: skip
    p = SlamPipeline(cfg, seq)
    while p.next_frame < stop:
        p.step(p.load_frame(p.next_frame))
    assert p.loop.counts()["loops_accepted"] >= 1
    p.save_checkpoint(tmp_path)
    q = SlamPipeline(cfg, seq)
    q.load_checkpoint(load_checkpoint_dict(tmp_path))
    q.run(None)
    np.testing.assert_array_equal(q.estimated_c2w(), ref.estimated_c2w())
    for k in ref.gmap.params:
        assert torch.equal(q.gmap.params[k], ref.gmap.params[k]), k
    assert torch.equal(q.gmap.anchors, ref.gmap.anchors)
    assert q.loop.rows == ref.loop.rows
    assert q.loop.counts() == ref.loop.counts()


@pytest.mark.slow
def test_kidnap_frames_are_lost_then_relocalised(tmp_path, one_thread):
    gap = (80, 90)  # zero depth in the second lap: the camera reappears 40 cm further on
    seq = _scene(tmp_path / "K", frames=2 * LAP_FRAMES, laps=2, kidnap=gap)
    p = _run(seq, ["loop.enabled=true"])
    lost = [s.index for s in p.stats if s.lost]
    assert lost[: gap[1] - gap[0]] == list(range(*gap))
    assert all(i < gap[1] + 5 for i in lost)  # relocalised within 5 frames of the gap's end
    reloc = [s.index for s in p.stats if s.relocalised]
    assert reloc and gap[1] <= reloc[0] < gap[1] + 5
    assert not any(p.stats[i].mapped or p.stats[i].keyframe for i in lost + reloc)
    est, gt = p.estimated_c2w(), np.stack(p.gt_poses)
    kept = [i for i in range(len(est)) if i not in lost]
    err = dict(zip(kept, ate_errors(est[kept], gt[kept]), strict=True))
    before = np.sqrt(np.mean([err[i] ** 2 for i in kept if i < gap[0]]))
    after = np.sqrt(np.mean([err[i] ** 2 for i in kept if i >= gap[1]]))
    assert after <= 1.5 * before, (before, after)
    # the run folder's loop outputs and metrics
    import json

    import open3d as o3d

    from sgtool.slam.metrics import loop_metrics
    from sgtool.slam.outputs import write_loop_outputs

    write_loop_outputs(tmp_path, p)
    pg = o3d.io.read_pose_graph(str(tmp_path / "posegraph.json"))
    assert len(pg.nodes) == len(p.keyframes)
    np.testing.assert_allclose(np.asarray(pg.nodes[-1].pose), p.poses[p.keyframes[-1].frame_index])
    rows = [json.loads(x) for x in (tmp_path / "loops.jsonl").read_text().splitlines()]
    assert rows == p.loop.rows
    assert any(r["source_kind"] == "relocalisation" and r["accepted"] for r in rows)
    m = loop_metrics(p)
    assert m["frames_lost"] == len(lost) and m["relocalisations"] == len(reloc) >= 1
    assert m["lost_frames"] == lost and m["relocalised_frames"] == reloc
