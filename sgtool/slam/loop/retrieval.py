"""Loop candidates for a query keyframe, from two sources:

- appearance (:func:`appearance_candidates`): bag-of-words similarity only, poses ignored, so
  a revisit is found however far the odometry has drifted;
- pose (:func:`pose_candidates`): what the map believes, keyframes near the query's believed
  pose whose view overlaps it (co-visibility: share of the query's points, moved by the
  believed poses, that land inside the keyframe's image in front of it).

Recent keyframes are the caller's ``exclude_ids`` (:func:`recent_ids` builds them); the query's
own id is always excluded. Ties are broken by the lower keyframe id (deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgtool.slam.loop.database import KeyframeDatabase, KeyframeEntry


@dataclass
class Candidate:
    """A keyframe worth verifying against the query."""

    kf_id: int
    score: float  # appearance: bag-of-words L1 score (0-1); pose: co-visibility (0-1)
    source: str  # "appearance" | "pose"


def recent_ids(db: KeyframeDatabase, kf_id: int, window: int) -> set[int]:
    """Ids of the ``window`` keyframes added last before ``kf_id`` (plus ``kf_id``), for
    ``exclude_ids``: loops with them are odometry, not loops."""
    ids = db.ids()
    if kf_id in db:
        ids = ids[: ids.index(kf_id)]
    return set(ids[max(0, len(ids) - window) :]) | {kf_id}


def appearance_candidates(
    db: KeyframeDatabase,
    query: KeyframeEntry,
    *,
    exclude_ids: set[int],
    top_k: int = 3,
    min_score: float = 0.05,
) -> list[Candidate]:
    """The ``top_k`` keyframes whose bag of words is most like the query's (pose ignored).

    Args:
        db: the database.
        query: a described frame (:meth:`KeyframeDatabase.describe`), in the database or not.
        exclude_ids: keyframes never returned (recent ones).
        top_k: at most this many.
        min_score: keep scores >= this (L1 score, 0-1).

    Returns:
        candidates, best first.
    """
    ids, scores = db.appearance_scores(query)
    keep = np.array(
        [i not in exclude_ids and i != query.kf_id for i in ids.tolist()], dtype=bool
    ) & (scores >= min_score)
    ids, scores = ids[keep], scores[keep]
    order = np.lexsort((ids, -scores))[:top_k]
    return [Candidate(int(ids[j]), float(scores[j]), "appearance") for j in order]


def covisibility(db: KeyframeDatabase, query: KeyframeEntry, target: KeyframeEntry) -> float:
    """Share of the query's points that, moved by the believed poses, project inside the
    target's image (database camera) at a positive depth; 0 when a pose is unknown."""
    if query.c2w is None or target.c2w is None or not len(query.points):
        return 0.0
    cam = db.camera
    T = np.linalg.inv(target.c2w) @ query.c2w  # query camera -> target camera
    p = query.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = cam.fx * p[:, 0] / zs + cam.cx
    v = cam.fy * p[:, 1] / zs + cam.cy
    inside = front & (u >= -0.5) & (u <= cam.width - 0.5) & (v >= -0.5) & (v <= cam.height - 0.5)
    return float(inside.mean())


def pose_candidates(
    db: KeyframeDatabase,
    query: KeyframeEntry,
    *,
    exclude_ids: set[int],
    max_distance_m: float = 0.5,
    max_angle_deg: float = 30.0,
    min_covisibility: float = 0.3,
    top_k: int = 3,
) -> list[Candidate]:
    """Keyframes whose believed pose is near the query's and whose view overlaps it.

    Args:
        db: the database.
        query: a described frame with a believed ``c2w`` (None: no candidates).
        exclude_ids: keyframes never returned.
        max_distance_m: camera centres at most this far apart.
        max_angle_deg: relative rotation at most this angle.
        min_covisibility: both ways (query -> keyframe and keyframe -> query), the smaller.
        top_k: at most this many, highest co-visibility first.
    """
    if query.c2w is None:
        return []
    cos_max = np.cos(np.radians(max_angle_deg))
    found: list[Candidate] = []
    for kf_id in db.ids():
        if kf_id in exclude_ids or kf_id == query.kf_id:
            continue
        entry = db[kf_id]
        if entry.c2w is None:
            continue
        if np.linalg.norm(entry.c2w[:3, 3] - query.c2w[:3, 3]) > max_distance_m:
            continue
        R = entry.c2w[:3, :3].T @ query.c2w[:3, :3]
        if (np.trace(R) - 1.0) / 2.0 < cos_max:
            continue
        covis = min(covisibility(db, query, entry), covisibility(db, entry, query))
        if covis >= min_covisibility:
            found.append(Candidate(kf_id, covis, "pose"))
    found.sort(key=lambda c: (-c.score, c.kf_id))
    return found[:top_k]
