"""Verify a loop candidate and turn it into a pose-graph constraint.

ORB matches with depth (mutual nearest neighbours under the Hamming distance, ratio test)
-> 3D-3D RANSAC (seeded Kabsch on 3-point samples, refitted on its inliers) -> point-to-plane
ICP on the keyframes' downscaled clouds, coarse to fine (numpy + scipy KD-tree, so bit-
reproducible) -> accept when there are enough feature inliers, the fitness is high and the
inlier RMSE low, and ICP stayed near the feature pose.
Every result, accepted or not, carries its reason. Works without a pose prior (``init=None``),
so a frame whose pose is unknown can be relocalised against a keyframe.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from sgtool.slam.loop.database import KeyframeEntry
from sgtool.slam.loop.vocabulary import unpack_bits

log = logging.getLogger(__name__)


@dataclass
class Registration:
    """The outcome of :func:`register`.

    Attributes:
        source, target: kf_id of the two entries (a frame index for a relocalisation query).
        T_target_source: [4, 4] float64, ``x_target_cam = T @ x_source_cam``.
        information: [6, 6] float64, Open3D's ``get_information_matrix_from_point_clouds``
            (:func:`information_matrix`) at the final pose, correspondences within the fitness
            search distance; zeros when rejected before ICP.
        fitness: share of source points on the target's surface at the final pose (0-1,
            :func:`plane_fitness`).
        inlier_rmse_m: RMS point-to-plane distance of those points, metres.
        feature_inliers: RANSAC inliers of the 3D-3D feature matches.
        accepted: whether it passed every check.
        reason: "accepted" or the first check that failed, with its numbers.
        matches: feature matches RANSAC started from.
        final_feature_inliers: feature matches within the RANSAC threshold at the final pose.
    """

    source: int
    target: int
    T_target_source: np.ndarray
    information: np.ndarray
    fitness: float
    inlier_rmse_m: float
    feature_inliers: int
    accepted: bool
    reason: str
    matches: int = 0
    final_feature_inliers: int = 0
    extra: dict = field(default_factory=dict)


def match_features(
    source: KeyframeEntry,
    target: KeyframeEntry,
    *,
    ratio: float = 0.8,
    max_hamming: int = 80,
) -> np.ndarray:
    """Mutual nearest-neighbour ORB matches between keypoints that have depth.

    Returns:
        [P, 2] int64 (source keypoint index, target keypoint index), sorted by source index.
    """
    s_ok = (
        np.flatnonzero(np.isfinite(source.keypoint_xyz[:, 0])) if len(source.keypoint_xyz) else []
    )
    t_ok = (
        np.flatnonzero(np.isfinite(target.keypoint_xyz[:, 0])) if len(target.keypoint_xyz) else []
    )
    if len(s_ok) < 1 or len(t_ok) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    a = unpack_bits(source.descriptors[s_ok])
    b = unpack_bits(target.descriptors[t_ok])
    dist = a.sum(1)[:, None] + b.sum(1)[None, :] - 2.0 * (a @ b.T)  # exact integers
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(s_ok))
    d1 = dist[rows, best]
    masked = dist.copy()
    masked[rows, best] = np.inf
    d2 = masked.min(axis=1)
    back = np.argmin(dist, axis=0)
    keep = (back[best] == rows) & (d1 <= max_hamming) & (d1 < ratio * d2)
    return np.stack([s_ok[keep], t_ok[best[keep]]], axis=1).astype(np.int64)


def kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rigid [4, 4] T minimising sum |T p - q|^2; p, q [N, 3] (or batched [B, N, 3])."""
    pc = p.mean(axis=-2, keepdims=True)
    qc = q.mean(axis=-2, keepdims=True)
    H = np.swapaxes(p - pc, -1, -2) @ (q - qc)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape, dtype=np.float64)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = qc[..., 0, :] - (R @ pc[..., 0, :, None])[..., 0]
    T = np.zeros((*H.shape[:-2], 4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _residuals(T: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|T p - q| for T [B, 4, 4] (or [4, 4]), p, q [N, 3] -> [B, N] (or [N])."""
    moved = p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]
    return np.linalg.norm(moved - q, axis=-1)


def ransac_rigid(
    p: np.ndarray,
    q: np.ndarray,
    *,
    threshold_m: float,
    iterations: int,
    seed: int,
    init: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """3-point RANSAC for q = T p, refitted on the best hypothesis' inliers (twice).

    Args:
        p, q: [N, 3] float64 matched points, N >= 3.
        threshold_m: inlier distance.
        iterations: hypotheses (samples drawn with ``np.random.default_rng(seed)``).
        seed: RANSAC seed.
        init: an extra hypothesis (e.g. the believed relative pose), or None.

    Returns:
        T [4, 4] float64 and the inlier mask [N] bool.
    """
    rng = np.random.default_rng(seed)
    n = len(p)
    samples = np.stack([rng.choice(n, size=3, replace=False) for _ in range(iterations)])
    ps, qs = p[samples], q[samples]  # [I, 3, 3]
    # reject samples whose pairwise distances disagree (cannot be one rigid motion)
    dp = np.linalg.norm(ps[:, [0, 1, 2]] - ps[:, [1, 2, 0]], axis=-1)
    dq = np.linalg.norm(qs[:, [0, 1, 2]] - qs[:, [1, 2, 0]], axis=-1)
    good = (np.abs(dp - dq) <= 2 * threshold_m).all(axis=1) & (dp.min(axis=1) > threshold_m)
    hyps = kabsch(ps[good], qs[good]) if good.any() else np.zeros((0, 4, 4))
    if init is not None:
        hyps = np.concatenate([hyps, np.asarray(init, dtype=np.float64)[None]], axis=0)
    if not len(hyps):
        return np.eye(4), np.zeros(n, dtype=bool)
    counts = (_residuals(hyps, p, q) <= threshold_m).sum(axis=1)
    T = hyps[int(np.argmax(counts))]  # first best: deterministic
    inliers = _residuals(T, p, q) <= threshold_m
    for _ in range(2):
        if inliers.sum() < 3:
            break
        T_new = kabsch(p[inliers], q[inliers])
        new_inliers = _residuals(T_new, p, q) <= threshold_m
        if new_inliers.sum() < inliers.sum():
            break
        T, inliers = T_new, new_inliers
    return T, inliers


def sample_spacing(points: np.ndarray, tree=None) -> float:
    """Median distance (m) from each point to its nearest neighbour; 0 for < 2 points."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 0.0
    pts = points.astype(np.float64)
    tree = cKDTree(pts) if tree is None else tree
    d, _ = tree.query(pts, k=2)
    return float(np.median(d[:, 1]))


def _se3_exp(x: np.ndarray) -> np.ndarray:
    """[6] (rotation vector, translation) -> [4, 4] (rotation by Rodrigues, then translation)."""
    w, v = x[:3], x[3:]
    theta = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        R = np.eye(3) + K
    else:
        R = np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * (K @ K)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = v
    return T


def point_to_plane_icp(
    source: KeyframeEntry,
    target: KeyframeEntry,
    T: np.ndarray,
    *,
    max_distance_m: float,
    iterations: int = 30,
    tree=None,
) -> np.ndarray:
    """Gauss-Newton point-to-plane ICP of ``source`` onto ``target`` from ``T`` (deterministic:
    scipy's KD-tree and numpy sums in a fixed order; Open3D 0.20's ICP gave results that
    differed in the last bits from run to run, even with OMP_NUM_THREADS=1).

    Args:
        source, target: entries with points (and target normals), camera frames.
        T: [4, 4] initial ``T_target_source``.
        max_distance_m: correspondences farther than this are ignored.
        iterations: at most this many steps (stops when the step is < 1e-7).
        tree: a ``scipy.spatial.cKDTree`` of the target points, or None.

    Returns:
        [4, 4] float64 refined ``T_target_source`` (``T`` when there are < 6 correspondences).
    """
    from scipy.spatial import cKDTree

    src = source.points.astype(np.float64)
    tgt = target.points.astype(np.float64)
    tn = target.normals.astype(np.float64)
    tree = cKDTree(tgt) if tree is None else tree
    T = np.array(T, dtype=np.float64)
    for _ in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, k=1, distance_upper_bound=max_distance_m)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], tgt[j[ok]], tn[j[ok]]
        r = ((p - q) * n).sum(axis=1)  # [C]
        J = np.concatenate([np.cross(p, n), n], axis=1)  # [C, 6]
        A = J.T @ J
        b = -(J.T @ r)
        try:
            x = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            break
        T = _se3_exp(x) @ T
        if np.linalg.norm(x) < 1e-7:
            break
    return T


def information_matrix(
    source: KeyframeEntry, target: KeyframeEntry, T: np.ndarray, max_distance_m: float, tree=None
) -> np.ndarray:
    """[6, 6] information of the registration, as Open3D's
    ``get_information_matrix_from_point_clouds`` defines it (sum of G^T G over nearest-
    neighbour correspondences within ``max_distance_m``, G the 3x6 Jacobian of the target
    point), summed in a fixed order so that it is bit-reproducible."""
    from scipy.spatial import cKDTree

    tgt = target.points.astype(np.float64)
    tree = cKDTree(tgt) if tree is None else tree
    p = source.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(p, k=1, distance_upper_bound=max_distance_m)
    t = tgt[j[np.isfinite(d)]]  # [C, 3]
    G = np.zeros((len(t), 3, 6))
    G[:, 0, 1], G[:, 0, 2], G[:, 0, 3] = t[:, 2], -t[:, 1], 1.0
    G[:, 1, 0], G[:, 1, 2], G[:, 1, 4] = -t[:, 2], t[:, 0], 1.0
    G[:, 2, 0], G[:, 2, 1], G[:, 2, 5] = t[:, 1], -t[:, 0], 1.0
    G = G.reshape(-1, 6)
    return G.T @ G


def plane_fitness(
    source: KeyframeEntry,
    target: KeyframeEntry,
    T: np.ndarray,
    *,
    search_m: float,
    inlier_m: float,
    min_normal_cos: float = 0.7,
    tree=None,
) -> tuple[float, float]:
    """Overlap of ``T @ source`` with ``target``, robust to sparse samples.

    A source point is an inlier when its nearest target point is within ``search_m``, their
    normals agree (cos >= ``min_normal_cos``) and it lies within ``inlier_m`` of that point's
    tangent plane. Open3D's point-to-point fitness would punish a sparse grid sample instead.

    Returns:
        fitness (inliers / source points, 0-1) and the inliers' RMS plane distance (m).
    """
    from scipy.spatial import cKDTree

    if not len(source.points) or not len(target.points):
        return 0.0, 0.0
    p = source.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    n = source.normals.astype(np.float64) @ T[:3, :3].T
    tgt = target.points.astype(np.float64)
    tree = cKDTree(tgt) if tree is None else tree
    d, j = tree.query(p, k=1, distance_upper_bound=search_m)
    near = np.isfinite(d)
    jj = np.where(near, j, 0)
    tn = target.normals.astype(np.float64)[jj]
    plane = np.abs(((p - tgt[jj]) * tn).sum(axis=1))
    inl = near & ((n * tn).sum(axis=1) >= min_normal_cos) & (plane <= inlier_m)
    if not inl.any():
        return 0.0, 0.0
    return float(inl.mean()), float(np.sqrt(np.mean(plane[inl] ** 2)))


def _pose_delta(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of a^-1 b."""
    d = np.linalg.inv(a) @ b
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(cos)))


def register(
    source: KeyframeEntry,
    target: KeyframeEntry,
    *,
    init: np.ndarray | None = None,
    min_inliers: int = 20,
    min_fitness: float = 0.3,
    max_rmse_m: float = 0.02,
    min_inlier_ratio: float = 0.0,
    ratio: float = 0.8,
    max_hamming: int = 80,
    ransac_threshold_m: float = 0.04,
    ransac_iterations: int = 1000,
    icp_distances_m: tuple[float, ...] = (0.08, 0.04, 0.02),
    icp_iterations: int = 30,
    max_icp_shift_m: float = 0.1,
    max_icp_shift_deg: float = 10.0,
    spacing_factor: float = 1.5,
    plane_inlier_m: float = 0.03,
    seed: int = 0,
) -> Registration:
    """Register ``source`` to ``target`` and decide whether the result is a trustworthy loop.

    Args:
        source, target: described frames (:meth:`KeyframeDatabase.describe`).
        init: [4, 4] believed ``T_target_source`` (an extra RANSAC hypothesis), or None when
            the poses are not to be trusted (appearance candidates, relocalisation).
        min_inliers: feature inliers needed (RANSAC, and again at the final pose).
        min_fitness: ICP fitness needed (0-1).
        max_rmse_m: ICP inlier RMSE allowed, metres.
        min_inlier_ratio: RANSAC inliers / matches needed.
        ratio, max_hamming: descriptor match filters (Lowe ratio, Hamming distance in bits).
        ransac_threshold_m: 3D inlier distance of a feature match.
        ransac_iterations: RANSAC hypotheses.
        icp_distances_m: ICP correspondence distances, coarse to fine; fitness and RMSE are
            measured at the last.
        icp_iterations: ICP iterations per stage.
        max_icp_shift_m, max_icp_shift_deg: ICP may move the feature pose at most this much.
        spacing_factor: ICP and fitness gates are at least this many times the target cloud's
            median point spacing.
        plane_inlier_m: a source point is a fitness inlier when it lies within this distance
            of the plane of its nearest target point (see :func:`plane_fitness`).
        seed: RANSAC seed.

    Returns:
        the :class:`Registration` (``accepted`` and ``reason`` say whether it is a loop).
    """
    eye = np.eye(4)

    def result(T, fitness=0.0, rmse=0.0, info=None, inl=0, n_match=0, final=0, reason=""):
        return Registration(
            source=int(source.kf_id),
            target=int(target.kf_id),
            T_target_source=np.array(T, dtype=np.float64),
            information=np.zeros((6, 6)) if info is None else np.array(info, dtype=np.float64),
            fitness=float(fitness),
            inlier_rmse_m=float(rmse),
            feature_inliers=int(inl),
            accepted=reason == "accepted",
            reason=reason,
            matches=int(n_match),
            final_feature_inliers=int(final),
        )

    pairs = match_features(source, target, ratio=ratio, max_hamming=max_hamming)
    n_match = len(pairs)
    if n_match < max(3, min_inliers):
        return result(
            eye, n_match=n_match, reason=f"{n_match} feature matches < {max(3, min_inliers)}"
        )
    p = source.keypoint_xyz[pairs[:, 0]].astype(np.float64)
    q = target.keypoint_xyz[pairs[:, 1]].astype(np.float64)
    T_feat, inliers = ransac_rigid(
        p, q, threshold_m=ransac_threshold_m, iterations=ransac_iterations, seed=seed, init=init
    )
    n_inl = int(inliers.sum())
    if n_inl < min_inliers:
        return result(
            T_feat, inl=n_inl, n_match=n_match, reason=f"{n_inl} feature inliers < {min_inliers}"
        )
    if n_inl < min_inlier_ratio * n_match:
        return result(
            T_feat,
            inl=n_inl,
            n_match=n_match,
            reason=f"feature inlier ratio {n_inl / n_match:.2f} < {min_inlier_ratio:.2f}",
        )
    if len(source.points) < 3 or len(target.points) < 3:
        return result(T_feat, inl=n_inl, n_match=n_match, reason="no depth for ICP")
    # correspondence gates never below the target cloud's sample spacing (a sparse grid
    # sample of a far wall has points ~10 cm apart)
    from scipy.spatial import cKDTree

    tree = cKDTree(target.points.astype(np.float64))
    spacing = sample_spacing(target.points, tree)
    T = T_feat
    for dist in icp_distances_m:
        T = point_to_plane_icp(
            source,
            target,
            T,
            max_distance_m=max(dist, spacing_factor * spacing),
            iterations=icp_iterations,
            tree=tree,
        )
    search = max(icp_distances_m[-1], spacing_factor * spacing)
    fitness, rmse = plane_fitness(
        source, target, T, search_m=search, inlier_m=plane_inlier_m, tree=tree
    )
    info = information_matrix(source, target, T, search, tree=tree)
    final = int((_residuals(T, p, q) <= ransac_threshold_m).sum())
    common = dict(fitness=fitness, rmse=rmse, info=info, inl=n_inl, n_match=n_match, final=final)
    shift_m, shift_deg = _pose_delta(T_feat, T)
    if shift_m > max_icp_shift_m or shift_deg > max_icp_shift_deg:
        return result(
            T,
            **common,
            reason=f"ICP moved {shift_m * 100:.1f} cm / {shift_deg:.1f} deg from the feature pose "
            f"(> {max_icp_shift_m * 100:.0f} cm / {max_icp_shift_deg:.0f} deg)",
        )
    if final < min_inliers:
        return result(
            T, **common, reason=f"{final} feature inliers at the ICP pose < {min_inliers}"
        )
    if fitness < min_fitness:
        return result(T, **common, reason=f"fitness {fitness:.2f} < {min_fitness:.2f}")
    if rmse > max_rmse_m:
        return result(
            T, **common, reason=f"inlier RMSE {rmse * 100:.2f} cm > {max_rmse_m * 100:.2f} cm"
        )
    return result(T, **common, reason="accepted")
