"""Place recognition and loop verification against ground truth (issue 27), printed as JSON.

Every EVERY-th frame of a sequence with ground-truth poses is a "keyframe" (described with its
true pose). Keyframes are added to a KeyframeDatabase in order; before each is added, it is the
query:
- retrieval: pose-independent appearance candidates (recent keyframes excluded); a query with
  a true revisit (an earlier, non-recent keyframe overlapping it by >= --overlap) is a hit at k
  when one of its top-k candidates truly overlaps it (recall@k);
- verification: the top --verify-k candidates are registered with no pose prior; an accepted
  registration whose relative pose is off the truth by > 5 cm or > 5 deg is a false accept.
With --all-pairs every pair of non-recent keyframes is also registered (verification alone).
True overlap: share of one keyframe's points that, moved by the true poses, land inside the
other's image within 3 cm + 3 % of its measured depth (the smaller of both directions).

usage: PYTHONPATH=$PWD python scripts/loop_bench.py SEQ [--every 10] [--downscale 0.25]
       [--crop 2] [--all-pairs] [--register '{"min_inliers": 20}'] [--db '{"num_words": 1000}']
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter

import numpy as np

from sgtool.data import open_sequence
from sgtool.slam.loop.database import KeyframeDatabase
from sgtool.slam.loop.retrieval import appearance_candidates, recent_ids
from sgtool.slam.loop.verify import register

FALSE_M, FALSE_DEG = 0.05, 5.0


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(T_true) @ T_est
    cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(cos)))


def true_overlap(a, b, depth_b: np.ndarray, camera) -> float:
    """Share of a's points seen by b at the measured depth (true poses)."""
    if not len(a.points):
        return 0.0
    T = np.linalg.inv(b.c2w) @ a.c2w
    p = a.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    ok = z > 0.05
    u = np.rint(camera.fx * p[:, 0] / np.where(ok, z, 1) + camera.cx).astype(np.int64)
    v = np.rint(camera.fy * p[:, 1] / np.where(ok, z, 1) + camera.cy).astype(np.int64)
    ok &= (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    d = np.zeros(len(p))
    d[ok] = depth_b[v[ok], u[ok]]
    ok &= (d > 0) & (np.abs(d - z) <= 0.03 + 0.03 * z)
    return float(ok.mean())


def reason_kind(reason: str) -> str:
    for key in (
        "ICP pose fits",
        "feature matches",
        "feature inliers at the ICP",
        "feature inliers",
        "ratio",
        "ICP moved",
        "fitness",
        "RMSE",
        "accepted",
    ):
        if key in reason:
            return key
    return reason


def _example(q, target, r, ov, em, ed) -> dict:
    return {
        "source": q.kf_id,
        "target": target.kf_id,
        "true_overlap": round(ov, 2),
        "error_cm": round(em * 100, 2),
        "error_deg": round(ed, 2),
        "matches": r.matches,
        "feature_inliers": r.feature_inliers,
        "final_feature_inliers": r.final_feature_inliers,
        "fitness": round(r.fitness, 4),
        "inlier_rmse_cm": round(r.inlier_rmse_m * 100, 3),
    }


def depth_time_poses(seq, frames) -> list[np.ndarray]:
    """True poses at each frame's depth timestamp (TUM: depth.txt, groundtruth.txt, rotation
    slerped, translation linear): the time the 3D points were measured."""
    from pathlib import Path

    from scipy.spatial.transform import Rotation, Slerp

    from sgtool.data.tum import read_groundtruth

    root = Path(seq.path)
    ts, poses = read_groundtruth(root / "groundtruth.txt")
    order = np.argsort(ts)
    ts, poses = ts[order], poses[order]
    slerp = Slerp(ts, Rotation.from_matrix(poses[:, :3, :3]))
    stamp = {}
    for line in (root / "depth.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, name = line.split()[:2]
            stamp[Path(name).name] = float(t)
    out = []
    for f in frames:
        t = np.clip(stamp[seq.entries[f.index].depth.name], ts[0], ts[-1])
        c2w = np.eye(4)
        c2w[:3, :3] = slerp([t]).as_matrix()[0]
        c2w[:3, 3] = [np.interp(t, ts, poses[:, k, 3]) for k in range(3)]
        out.append(c2w)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--downscale", type=float, default=0.25)
    ap.add_argument("--crop", type=int, default=2)
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--recent", type=int, default=3, help="keyframes before the query excluded")
    ap.add_argument("--overlap", type=float, default=0.3, help="true revisit: overlap >= this")
    ap.add_argument("--disjoint", type=float, default=0.05, help="no overlap: overlap < this")
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--verify-k", type=int, default=3)
    ap.add_argument("--all-pairs", action="store_true")
    ap.add_argument("--register", default="{}", help="JSON keyword arguments of register()")
    ap.add_argument("--db", default="{}", help="JSON keyword arguments of KeyframeDatabase()")
    ap.add_argument(
        "--gt-at",
        choices=("rgb", "depth"),
        default="rgb",
        help="TUM: judge against the true pose at the colour (default) or depth timestamp",
    )
    ap.add_argument("--dump", default="", help="write every all-pairs registration here (jsonl)")
    args = ap.parse_args()
    reg_kw = json.loads(args.register)
    db_kw = json.loads(args.db)

    seq = open_sequence(args.sequence, downscale=args.downscale, crop=args.crop)
    camera = seq.camera
    n = len(seq) if not args.max_frames else min(len(seq), args.max_frames)
    frames = [seq[i] for i in range(0, n, args.every)]
    frames = [f for f in frames if f.c2w is not None]
    tum = os.path.isfile(os.path.join(args.sequence, "depth.txt"))
    depth_gt = depth_time_poses(seq, frames) if tum else None
    if args.gt_at == "depth" and depth_gt is not None:
        for f, c2w in zip(frames, depth_gt, strict=True):
            f.c2w = c2w
    db = KeyframeDatabase(camera, **db_kw)
    t0 = time.perf_counter()
    entries = [db.describe(f.index, f.rgb, f.depth_m, f.c2w) for f in frames]
    describe_ms = (time.perf_counter() - t0) * 1000 / len(entries)
    depths = [f.depth_m for f in frames]
    k = len(entries)
    overlap = np.eye(k)
    for i in range(k):
        for j in range(i):
            o = min(
                true_overlap(entries[i], entries[j], depths[j], camera),
                true_overlap(entries[j], entries[i], depths[i], camera),
            )
            overlap[i, j] = overlap[j, i] = o

    hits = {kk: 0 for kk in sorted({1, 3, args.top_k}) if kk <= args.top_k}
    queries_with_revisit = 0
    query_ms, verify_ms = [], []
    cand_stats = Counter()
    cand_errors = []
    reasons = Counter()
    index_of = {e.kf_id: i for i, e in enumerate(entries)}
    add_ms = []
    false_examples = []
    for qi, q in enumerate(entries):
        if len(db):
            exclude = recent_ids(db, -1, args.recent)
            t = time.perf_counter()
            cands = appearance_candidates(db, q, exclude_ids=exclude, top_k=args.top_k)
            query_ms.append((time.perf_counter() - t) * 1000)
            eligible = [index_of[i] for i in db.ids() if i not in exclude]
            positives = {j for j in eligible if overlap[qi, j] >= args.overlap}
            if positives:
                queries_with_revisit += 1
                for kk in hits:
                    if any(index_of[c.kf_id] in positives for c in cands[:kk]):
                        hits[kk] += 1
            for c in cands[: args.verify_k]:
                target = db[c.kf_id]
                t = time.perf_counter()
                r = register(q, target, **reg_kw)
                verify_ms.append((time.perf_counter() - t) * 1000)
                truth = np.linalg.inv(target.c2w) @ q.c2w
                em, ed = pose_error(r.T_target_source, truth)
                ov = overlap[qi, index_of[c.kf_id]]
                cand_stats["tested"] += 1
                cand_stats["overlapping" if ov >= args.overlap else "other"] += 1
                reasons[reason_kind(r.reason)] += 1
                if r.accepted:
                    cand_stats["accepted"] += 1
                    bad = em > FALSE_M or ed > FALSE_DEG
                    cand_stats["false_accepts" if bad else "correct_accepts"] += 1
                    if ov >= args.overlap and not bad:
                        cand_stats["correct_accepts_overlapping"] += 1
                    cand_errors.append((em, ed))
                    if bad and len(false_examples) < 10:
                        false_examples.append(_example(q, target, r, ov, em, ed))
        t = time.perf_counter()
        db.add(q)
        add_ms.append((time.perf_counter() - t) * 1000)

    out = {
        "sequence": os.path.basename(os.path.normpath(args.sequence)),
        "camera": f"{camera.width}x{camera.height}",
        "every": args.every,
        "gt_at": args.gt_at,
        "keyframes": k,
        "recent_excluded": args.recent,
        "bytes_per_keyframe": round(db.nbytes() / max(1, len(db))),
        "entry_bytes_per_keyframe": round(sum(e.nbytes() for e in entries) / k),
        "vocabulary_words": len(db.vocabulary) if db.vocabulary is not None else 0,
        "ms_describe": round(describe_ms, 1),
        "ms_add_mean": round(float(np.mean(add_ms)), 1),
        "ms_add_max": round(float(np.max(add_ms)), 1),
        "retrieval": {
            "queries_with_revisit": queries_with_revisit,
            **{
                f"recall_at_{kk}": round(v / max(1, queries_with_revisit), 3)
                for kk, v in hits.items()
            },
            "ms_per_query": round(float(np.mean(query_ms)), 2) if query_ms else None,
        },
        "verify_candidates": {
            **dict(cand_stats),
            "precision": round(cand_stats["correct_accepts"] / max(1, cand_stats["accepted"]), 3),
            "recall_overlapping": round(
                cand_stats["correct_accepts_overlapping"] / max(1, cand_stats["overlapping"]), 3
            ),
            "max_error_accepted_cm": round(max((e[0] for e in cand_errors), default=0) * 100, 2),
            "max_error_accepted_deg": round(max((e[1] for e in cand_errors), default=0), 2),
            "ms_per_verification": round(float(np.mean(verify_ms)), 1) if verify_ms else None,
            "reasons": dict(reasons),
            "false_accept_examples": false_examples,
        },
    }
    if args.all_pairs:
        st = Counter()
        errs = []
        pair_false = []
        dump = open(args.dump, "w") if args.dump else None  # noqa: SIM115 - closed below
        t = time.perf_counter()
        for i in range(k):
            for j in range(i - args.recent):
                ov = overlap[i, j]
                kind = (
                    "overlapping"
                    if ov >= args.overlap
                    else "disjoint"
                    if ov < args.disjoint
                    else "partial"
                )
                r = register(entries[i], entries[j], **reg_kw)
                st[f"{kind}_pairs"] += 1
                if dump is not None:
                    em, ed = pose_error(
                        r.T_target_source, np.linalg.inv(entries[j].c2w) @ entries[i].c2w
                    )
                    rec = _example(entries[i], entries[j], r, ov, em, ed)
                    rec.update(accepted=r.accepted, reason=r.reason, **r.extra)
                    if depth_gt is not None:
                        e2 = pose_error(r.T_target_source, np.linalg.inv(depth_gt[j]) @ depth_gt[i])
                        rec.update(error_depth_time_cm=e2[0] * 100, error_depth_time_deg=e2[1])
                    dump.write(json.dumps(rec) + "\n")
                if r.accepted:
                    em, ed = pose_error(
                        r.T_target_source, np.linalg.inv(entries[j].c2w) @ entries[i].c2w
                    )
                    bad = em > FALSE_M or ed > FALSE_DEG
                    st[f"{kind}_{'false' if bad else 'correct'}_accepts"] += 1
                    st["false_accepts" if bad else "correct_accepts"] += 1
                    if depth_gt is not None:
                        e2 = pose_error(r.T_target_source, np.linalg.inv(depth_gt[j]) @ depth_gt[i])
                        if e2[0] > FALSE_M or e2[1] > FALSE_DEG:
                            st["false_accepts_vs_depth_time_truth"] += 1
                    errs.append((em, ed))
                    if bad and len(pair_false) < 10:
                        pair_false.append(_example(entries[i], entries[j], r, ov, em, ed))
        if dump is not None:
            dump.close()
        pairs = sum(v for kk, v in st.items() if kk.endswith("_pairs"))
        out["verify_all_pairs"] = {
            **dict(st),
            "recall_overlapping": round(
                st["overlapping_correct_accepts"] / max(1, st["overlapping_pairs"]), 3
            ),
            "precision": round(
                st["correct_accepts"] / max(1, st["correct_accepts"] + st["false_accepts"]), 3
            ),
            "median_error_accepted_cm": round(float(np.median([e[0] for e in errs])) * 100, 2)
            if errs
            else None,
            "ms_per_pair": round((time.perf_counter() - t) * 1000 / max(1, pairs), 1),
            "false_accept_examples": pair_false,
        }
    out["load"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
