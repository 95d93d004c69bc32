"""Semantic-informed bundle adjustment (SemGauss-SLAM, DESIGN.md "Semantic-informed BA").

Every ``ba.every`` frames the pipeline calls :func:`bundle_adjust` after mapping. It picks a
window of ``ba.window`` keyframes (the newest plus those that see most of it, or simply the
most recent ones: ``ba.selection``), adds the non-keyframe ``frames`` the pipeline passes
(``ba.recent_frames`` of those tracked since the previous call), keeps the pairs that see each
other (co-visibility measured by projecting sampled observed pixels), and jointly optimises
the poses (the oldest keyframe of the window stays fixed: gauge freedom) and the Gaussians
with Adam on

    L = L_BA + obs_weight * mean_k L_obs(k)
    L_BA = mean over directed pairs (i, j) of
           sem_weight L1(E_i, warp(E_j)) + rgb_weight L1(C_i, warp(C_j))
           + depth_weight L1(z_i->j, warp(D_j))

E, C, D are the feature, colour and depth renders at the keyframes' current poses; D is
normalised by the silhouette. ``warp`` back-projects each pixel of i with D_i, moves it by
``w2c_j @ c2w_i``, projects it into j and samples j's render bilinearly
(:func:`sgtool.geometry.warp.warp_to`); ``z_i->j`` is the depth of that point in camera j.
Pixels count when they are in j's view, both silhouettes exceed ``ba.sil_threshold`` and the
projected depth agrees with D_j to within ``ba.occlusion_threshold_m`` (else occluded).

Render-to-render terms alone are satisfied by any map that is self-consistent, so the map may
drift away from the data; ``L_obs`` anchors it: each keyframe's render against its own
observation with the mapping weights (``mapping.rgb_weight`` L1 rgb, ``mapping.depth_weight``
L1 depth, ``mapping.feature_weight`` L1 features, ``mapping.ce_weight`` CE of the frozen
classifier) over pixels with valid depth and silhouette above ``ba.sil_threshold``, as in
tracking (no SSIM term: on CPU it costs more than a render).
Adam starts close to an optimum and oscillates around it, so, as in tracking, the iterate with
the lowest objective (the initial state included) is the one written back; when no iterate
beats the start by the fraction ``ba.min_gain`` nothing changes (``reverted``): after
converged tracking the poses sit at an optimum of the observation terms, and a small joint
decrease is bought by trading map error for pose error.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import time
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from sgtool.config import BAConfig, BATerm, MappingConfig
from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import (
    c2w_to_w2c,
    pose_from_quaternion_translation,
    rotation_angle_deg,
)
from sgtool.geometry.warp import backproject, warp_to
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render import Renderer
from sgtool.slam.ba_geometry import (
    DepthView,
    GeoSettings,
    consistency,
    depth_view,
    gauss_newton,
    huber_loss,
    planes,
    residuals,
)
from sgtool.slam.fused import FusedAdam
from sgtool.slam.losses import cross_entropy_loss, l1_loss

__all__ = ["bundle_adjust", "covisibility", "select_keyframes", "select_pairs"]

log = logging.getLogger(__name__)

TERMS = typing.get_args(BATerm)  # ba.terms (checked by config.validate)
RENDER_TERMS = ("sem", "rgb", "depth")  # the paper's warp terms (need renders)
# the held-out inlier share may fall by this much (a handful of the ~50k held-out pixels of a
# long window: seed 2's second call lost 0.9999 -> 0.9999 while its residual fell 2.8x)
INLIER_SLACK = 1e-3


class KeyframeLike(Protocol):
    """What BA reads from a keyframe (sgtool.slam.keyframes.Keyframe satisfies it)."""

    frame_index: int
    c2w: Tensor  # [4, 4] float32, current estimate; updated in place by BA
    rgb: Tensor  # [H, W, 3]
    depth: Tensor  # [H, W] metres, 0 = invalid
    labels: Tensor | None  # [H, W] int64
    feature_target: Tensor | None  # [H, W, F]


# co-visibility --------------------------------------------------------------------------------
def _sample_points(kf: KeyframeLike, K: Tensor, samples: int, device) -> Tensor:  # noqa: N803
    """World points [P, 3] of up to ``samples`` valid-depth pixels of ``kf`` (regular stride)."""
    depth = kf.depth.to(device=device, dtype=torch.float32)
    pts = backproject(depth, K)[depth > 0]
    if pts.shape[0] > samples:
        step = pts.shape[0] / samples
        pts = pts[(torch.arange(samples, device=device) * step).long()]
    c2w = kf.c2w.to(device=device, dtype=torch.float32)
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


def covisibility(
    keyframes: list[KeyframeLike], camera: Camera, samples: int = 400, device="cpu"
) -> Tensor:
    """[M, M] fraction of keyframe i's sampled valid pixels that project inside keyframe j.

    Uses the observed depth and the current pose estimates (not a render), so it is cheap:
    all points go through all cameras in one batched projection (a loop over pairs of tiny
    tensor ops cost seconds per call on a busy 2-core machine). A keyframe without valid depth
    has an all-zero row.
    """
    K = torch.as_tensor(camera.K, dtype=torch.float32, device=device)  # noqa: N806
    m = len(keyframes)
    pts = [_sample_points(kf, K, samples, device) for kf in keyframes]
    counts = torch.tensor([p.shape[0] for p in pts], dtype=torch.float32, device=device)
    owner = torch.repeat_interleave(torch.arange(m, device=device), counts.long())
    inside = _inside(torch.cat(pts), _stacked_w2c(keyframes, device), camera)  # [M, P]
    hits = torch.zeros(m, m, device=device).index_add_(1, owner, inside.float())  # [j, i]
    out = (hits / counts.clamp_min(1.0)).T.contiguous()
    idx = (counts > 0).nonzero()[:, 0]
    out[idx, idx] = 1.0
    return out.cpu()


def select_keyframes(
    keyframes: list[KeyframeLike], camera: Camera, ba: BAConfig, device="cpu"
) -> list[KeyframeLike]:
    """The BA window, oldest first.

    ``ba.selection = "recent"``: the last ``ba.window`` keyframes. ``"covisible"``: the newest
    keyframe plus the ``ba.window - 1`` keyframes (of all so far) that see most of it (overlap
    >= ``ba.min_overlap``), so an old, well-anchored keyframe that sees the current area joins
    the window and, being the oldest, holds the gauge.
    """
    if ba.window <= 0 or not keyframes:
        return []
    if ba.selection == "recent" or len(keyframes) <= ba.window:
        return list(keyframes[-ba.window :])
    newest = keyframes[-1]
    K = torch.as_tensor(camera.K, dtype=torch.float32, device=device)  # noqa: N806
    pts = _sample_points(newest, K, ba.overlap_samples, device)
    if pts.shape[0] == 0:
        fractions = [0.0] * (len(keyframes) - 1)
    else:
        inside = _inside(pts, _stacked_w2c(keyframes[:-1], device), camera)
        fractions = inside.float().mean(dim=1).tolist()
    scores = [(f, idx) for idx, f in enumerate(fractions)]
    scores.sort(key=lambda x: (-x[0], -x[1]))
    chosen = sorted(i for f, i in scores[: ba.window - 1] if f >= ba.min_overlap)
    return [keyframes[i] for i in chosen] + [newest]


def _stacked_w2c(keyframes: list[KeyframeLike], device) -> Tensor:
    """[M, 4, 4] world-to-camera of the keyframes' current poses."""
    c2w = torch.stack([kf.c2w.to(device=device, dtype=torch.float32) for kf in keyframes])
    return c2w_to_w2c(c2w)


def _inside(pts: Tensor, w2c: Tensor, camera: Camera) -> Tensor:
    """[M, P] bool: world point p (of [P, 3]) projects inside the image of camera m
    (``w2c`` [M, 4, 4]) and lies more than 1 cm in front of it."""
    p = torch.einsum("mij,pj->mpi", w2c[:, :3, :3], pts) + w2c[:, None, :3, 3]
    z = p[..., 2]
    zs = z.clamp_min(1e-6)
    u = camera.fx * p[..., 0] / zs + camera.cx
    v = camera.fy * p[..., 1] / zs + camera.cy
    inside = (z > 0.01) & (u >= 0) & (u <= camera.width - 1)
    return inside & (v >= 0) & (v <= camera.height - 1)


def select_pairs(
    overlap: Tensor, min_overlap: float, max_pairs: int, per_view: int = 0
) -> list[tuple[int, int]]:
    """Directed pairs (i, j), i != j, with overlap >= ``min_overlap``, most co-visible first,
    at most ``max_pairs`` (0 = no limit). A pair is kept only if both directions qualify.

    With ``per_view`` = k > 0 only the pairs of each view with its k most co-visible partners
    are candidates (both directions), so that every view of a long window keeps links to the
    views that see it best instead of the cap going to the neighbours of one stretch.
    """
    m = overlap.shape[0]
    sym = torch.minimum(overlap, overlap.T)
    cands = [(float(sym[i, j]), i, j) for i in range(m) for j in range(m) if i != j]
    cands = [c for c in cands if c[0] >= min_overlap]
    if per_view > 0:
        keep: set[tuple[int, int]] = set()
        for k in range(m):
            mine = sorted((c for c in cands if c[1] == k), key=lambda c: (-c[0], c[2]))
            for _, i, j in mine[:per_view]:
                keep |= {(i, j), (j, i)}
        cands = [c for c in cands if (c[1], c[2]) in keep]
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    if max_pairs > 0:
        cands = cands[:max_pairs]
    return [(i, j) for _, i, j in cands]


# the optimisation -----------------------------------------------------------------------------
def _delta_pose(q: Tensor, t: Tensor) -> Tensor:
    return pose_from_quaternion_translation(q, t)


def bundle_adjust(
    gmap: GaussianMap,
    keyframes: list[KeyframeLike],
    camera: Camera,
    ba: BAConfig,
    mapping: MappingConfig,
    renderer: Renderer,
    *,
    classifier: torch.nn.Module | None = None,
    frames: list[KeyframeLike] | None = None,
    select: bool = True,
) -> dict[str, Any]:
    """Refine a window of keyframe poses (and ``frames``) and / or the map (in place).

    Two stages, then the guard:

    1. geometric (``"geo"`` in ``ba.terms`` and ``ba.optimise`` moves poses): Gauss-Newton on
       the observed-depth point-to-plane residuals of the fit pixels over every co-visible pair
       (:func:`sgtool.slam.ba_geometry.gauss_newton`), poses only, no render;
    2. render (``ba.iterations`` > 0 and a render term in ``ba.terms`` or ``ba.optimise`` moves
       the map): Adam on the paper's warp terms + observation anchor (+ ``ba.geo_weight`` x
       the geometric term), from stage 1's poses; kept only if it lowers its objective by
       ``ba.min_gain``;
    3. guard (``ba.guard``, when a pose moved): the held-out pixels' consistency
       (:func:`sgtool.slam.ba_geometry.consistency`) must improve: truncated residual down by
       ``ba.guard_min_gain`` and inlier share not lower; with ``ba.guard_photo`` the observed
       colours of the held-out matches must agree as well as before (L1 up by at most
       ``ba.guard_photo_rel``); with ``ba.guard_map`` the map rendered at the new poses must
       explain the most moved views as well. Else everything is reverted.

    Args:
        gmap: the map; its parameters are updated in place (same tensor objects).
        keyframes: all keyframes so far, oldest first; ``ba.window`` of them are used
            (:func:`select_keyframes`), or, with ``select=False``, exactly these (the first
            holds the gauge), e.g. the keyframes a loop correction moved. Their ``c2w`` [4, 4]
            tensors are overwritten in place with the refined poses.
        camera: SLAM-resolution intrinsics (keyframe images are camera.height x camera.width).
        ba: the ``[ba]`` settings (checked by :func:`sgtool.config.validate`).
        mapping: the ``[mapping]`` settings: observation-loss weights and the map's learning
            rates (:meth:`~sgtool.config.MappingConfig.param_lrs`, x ``ba.map_lr_scale``).
        renderer: backend, near plane and device (the optimisation runs on its device).
        classifier: frozen head F -> C for the cross-entropy part of the observation loss, or
            None (no CE term).
        frames: extra non-keyframe frames (``ba.recent_frames``; same fields as a keyframe)
            whose poses join the optimisation, free, with their own observation loss and
            warp pairs; their ``c2w`` tensors are overwritten in place too. The gauge stays
            the oldest keyframe of the window.
        select: pick the window from ``keyframes`` (True) or use them as given (False).

    Returns:
        stats dict: ``seconds``, ``iterations`` (Adam steps), ``geo_steps`` (Gauss-Newton
        steps), ``loss_before``, ``loss_after`` (render objective at the start and at the best
        iterate), ``ba_loss_before/after`` (its warp part), ``geo_loss_before/after`` (mean
        Huber loss of the fit residuals, metres), ``guard_before`` / ``guard_after``
        (held-out ``inlier_share``, ``residual_mm``, ``landed``), ``pairs`` (directed pairs
        of the render stage), ``geo_pairs``, ``keyframes`` (frame indices of the window:
        keyframes, then ``frames``), ``max_pose_change_cm`` / ``max_pose_change_deg``,
        ``reverted`` (nothing changed although BA ran), ``reason`` (why accepted or
        reverted) and ``skipped`` (a reason string, or "" when BA ran).
    """
    t0 = time.perf_counter()
    device = renderer.device
    window = select_keyframes(keyframes, camera, ba, device) if select else list(keyframes)
    if window and frames:
        window = window + list(frames)  # keyframes first: window[0] holds the gauge
    stats = _new_stats(window)
    pairs, all_pairs, reason = _pairs_or_skip(gmap, window, camera, ba, device)
    if reason:
        return _finish(stats, t0, reason)
    stats["pairs"], stats["geo_pairs"] = len(pairs), len(all_pairs)
    settings = GeoSettings(
        ba.occlusion_threshold_m, ba.geo_max_normal_deg, ba.geo_huber_m, renderer.near
    )
    K = torch.as_tensor(camera.K, dtype=torch.float64)  # noqa: N806
    views = [_view_of(kf, K, ba) for kf in window]
    start = [kf.c2w.detach().cpu().to(torch.float64) for kf in window]
    poses = start
    moves_poses = ba.optimise in ("poses", "both")
    if "geo" in ba.terms and moves_poses and ba.geo_iterations > 0:
        poses, info = gauss_newton(
            views, start, all_pairs, camera, settings, ba.geo_iterations, final_loss=False
        )  # the guard measures the result on the held-out pixels anyway
        stats["geo_steps"] = info["steps"]
        stats["geo_loss_before"], stats["geo_loss_after"] = info["loss_before"], info["loss_after"]
    new_map = None
    if ba.iterations > 0 and (set(ba.terms) & set(RENDER_TERMS) or ba.optimise != "poses"):
        poses, new_map = _render_stage(
            gmap, window, pairs, views, poses, camera, ba, mapping, renderer, classifier, stats
        )  # fmt: skip
    moved = [k for k in range(1, len(window)) if not torch.equal(poses[k], start[k])]
    if moved and ba.guard:
        before = consistency(views, start, all_pairs, camera, settings, ba.guard_inlier_m)
        after = consistency(views, poses, all_pairs, camera, settings, ba.guard_inlier_m)
        ok, why = _guard_verdict(before, after, ba.guard_min_gain)
        if ok and ba.guard_photo:  # consistency() measured it on the same matches
            ok, why = _photo_verdict(before, after, ba.guard_photo_rel, why)
        if ok and ba.guard_map:
            params = new_map if new_map is not None else gmap.params
            seen = _most_moved(start, poses, moved, ba.guard_map_views)
            before.update(_map_agreement(gmap.params, window, start, seen, camera, renderer, ba))
            after.update(_map_agreement(params, window, poses, seen, camera, renderer, ba))
            ok, why = _map_verdict(before, after, ba.guard_rgb_rel, why)
        stats["guard_before"], stats["guard_after"] = before, after
        stats["reason"] = why
        if not ok:
            stats["reverted"] = True
            log.info("bundle adjustment reverted by the guard: %s", why)
            return _finish(stats, t0)
    elif not moved and new_map is None:
        stats["reverted"] = True
        stats["reason"] = stats["reason"] or "nothing moved"
        return _finish(stats, t0)
    else:
        stats["reason"] = stats["reason"] or (
            "map only (no pose moved; guard not applicable)" if not moved else "guard off"
        )
    _write_back(window, start, poses, moved, new_map, gmap, stats)
    stats["poses_moved"], stats["map_changed"] = bool(moved), new_map is not None
    log.info(
        "bundle adjustment: %d views, %d pairs, max pose change %.3f cm (%s)",
        len(window), len(all_pairs), stats["max_pose_change_cm"], stats["reason"],
    )  # fmt: skip
    return _finish(stats, t0)


def _view_of(kf: KeyframeLike, K: Tensor, ba: BAConfig) -> DepthView:  # noqa: N803
    """``kf``'s observed geometry (:func:`depth_view`), built once per keyframe and settings and
    kept on it (a keyframe's depth never changes and it joins many windows; only the target
    planes, the sample points and colour are kept, about 1 MB at 160x120)."""
    key = (ba.geo_samples, ba.geo_edge_rel, ba.geo_normal_deg, ba.guard_photo,
           kf.depth.data_ptr(), tuple(K.flatten().tolist()))  # fmt: skip
    cached = getattr(kf, "_ba_view", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    rgb = kf.rgb.cpu() if ba.guard_photo else None
    view = depth_view(kf.depth.cpu(), K, ba.geo_samples, ba.geo_edge_rel, ba.geo_normal_deg, rgb)
    planes(view)
    view.vertices = view.normals = torch.empty(0, dtype=torch.float64)  # in the planes now
    with contextlib.suppress(AttributeError):  # a frozen / slotted stand-in: no cache
        kf._ba_view = (key, view)  # type: ignore[attr-defined]
    return view


def _guard_verdict(before: dict, after: dict, min_gain: float) -> tuple[bool, str]:
    """(accept?, why): the held-out truncated residual must fall by ``min_gain`` (relative) and
    the held-out inlier share must not fall (by more than ``INLIER_SLACK``)."""
    text = (
        f"held-out residual {before['residual_mm']:.4f} -> {after['residual_mm']:.4f} mm, "
        f"inliers {before['inlier_share']:.4f} -> {after['inlier_share']:.4f}"
    )
    if not math.isfinite(after["residual_mm"]) or not math.isfinite(before["residual_mm"]):
        return False, "guard: no held-out pixel lands in a partner view"
    if not after["residual_mm"] < (1.0 - min_gain) * before["residual_mm"]:
        return False, f"guard: {text} (needs -{100 * min_gain:g} %)"
    if after["inlier_share"] < before["inlier_share"] - INLIER_SLACK:
        return False, f"guard: {text} (fewer inliers)"
    return True, f"accepted: {text}"


def _most_moved(start: list[Tensor], poses: list[Tensor], moved: list[int], n: int) -> list[int]:
    """The ``n`` views of ``moved`` whose camera centre moved most (all when ``n`` = 0), in
    window order: the map check renders each twice, so a long window is checked where it
    changed most."""
    if n <= 0 or len(moved) <= n:
        return list(moved)
    shift = {k: float((poses[k][:3, 3] - start[k][:3, 3]).norm()) for k in moved}
    return sorted(sorted(moved, key=lambda k: (-shift[k], k))[:n])


def _photo_verdict(before: dict, after: dict, rel: float, why: str) -> tuple[bool, str]:
    """(accept?, why): the observed colours of the held-out matches must agree at least as
    well as before (mean L1 not higher by more than the fraction ``rel``)."""
    b, a = before.get("rgb_l1", math.nan), after.get("rgb_l1", math.nan)
    if not (math.isfinite(a) and math.isfinite(b)):
        return True, f"{why}; no colour match"
    text = f"held-out colour L1 {b:.5f} -> {a:.5f}"
    if not a <= (1.0 + rel) * b:
        return False, f"guard: {text} (needs <= +{100 * rel:g} %; the colours disagree more)"
    return True, f"{why}; {text}"


@torch.no_grad()
def _map_agreement(params, window, poses, moved, camera, renderer, ba: BAConfig) -> dict:
    """How well the map, rendered at ``poses``, explains the moved views' observations:
    ``map_depth_inliers`` (share of valid-depth pixels whose rendered depth / silhouette is
    within ``ba.guard_inlier_m``, silhouette > 0.5) and ``map_rgb_l1`` (mean colour L1 there)."""
    inputs = GaussianMap({k: v.detach() for k, v in params.items()}).render_inputs()
    inl, total, l1, covered = 0.0, 0.0, 0.0, 0.0
    for k in moved:
        w2c = c2w_to_w2c(poses[k].to(device=renderer.device, dtype=torch.float32))
        out = renderer.render(*inputs, camera, w2c)
        kf = _observation(window[k], renderer.device)
        valid = kf.depth > 0
        seen = valid & (out.silhouette > 0.5)
        depth = out.depth / out.silhouette.clamp_min(1e-3)
        inl += float((seen & ((depth - kf.depth).abs() < ba.guard_inlier_m)).sum())
        total += float(valid.sum())
        l1 += float((out.rgb - kf.rgb).abs().mean(-1)[seen].sum())
        covered += float(seen.sum())
    return {
        "map_depth_inliers": inl / total if total else math.nan,
        "map_rgb_l1": l1 / covered if covered else math.nan,
    }


def _map_verdict(before: dict, after: dict, rgb_rel: float, why: str) -> tuple[bool, str]:
    """(accept?, why): the map must explain the moved views as well as before: depth inlier
    share not lower (by more than 0.001), colour L1 not higher by more than ``rgb_rel``."""
    text = (
        f"map depth inliers {before['map_depth_inliers']:.4f} -> "
        f"{after['map_depth_inliers']:.4f}, rgb L1 {before['map_rgb_l1']:.4f} -> "
        f"{after['map_rgb_l1']:.4f}"
    )
    if not after["map_depth_inliers"] >= before["map_depth_inliers"] - 1e-3:
        return False, f"guard: {text} (the map explains the views less well)"
    if not after["map_rgb_l1"] <= (1.0 + rgb_rel) * before["map_rgb_l1"]:
        return False, f"guard: {text} (the map explains the views less well)"
    return True, f"{why}; {text}"


def _render_stage(gmap, window, pairs, views, poses, camera, ba, mapping, renderer, classifier,
                  stats):  # fmt: skip
    """Stage 2 of :func:`bundle_adjust`: Adam on the render objective from ``poses`` (float64
    list). Returns (poses, new map parameters or None); unchanged when the objective does not
    drop by ``ba.min_gain`` or the pair list is empty."""
    if not pairs:
        return poses, None
    problem = _Problem.build(
        gmap, window, pairs, views, poses, camera, ba, mapping, renderer, classifier
    )
    with _frozen(classifier):
        loss_before, best = _optimise(problem, stats)
    stats["loss_before"], stats["ba_loss_before"] = loss_before
    if best is None:
        stats["reason"] = "render stage: no finite iterate"
        return poses, None
    stats["loss_after"], stats["ba_loss_after"] = best[0], best[1]
    # no iterate improved on the start, or too little to trust the pose moves: change nothing
    if not best[0] < (1.0 - ba.min_gain) * loss_before[0] or not best[0] < loss_before[0]:
        stats["reason"] = (
            f"render stage kept out: loss {loss_before[0]:.4f} -> best {best[0]:.4f}, less than "
            f"ba.min_gain = {ba.min_gain:g}"
        )
        log.info("bundle adjustment: %s", stats["reason"])
        return poses, None
    best_q, best_t, best_map = best[2]
    out = list(poses)
    with torch.no_grad():
        for k in problem.movable:
            new = problem.c2w0[k] @ _delta_pose(best_q[k], best_t[k])
            out[k] = new.detach().cpu().to(torch.float64)
    return out, best_map


# the steps of bundle_adjust -------------------------------------------------------------------
def _new_stats(window: list[KeyframeLike]) -> dict[str, Any]:
    """The stats dict of a call that has not run yet (see :func:`bundle_adjust`)."""
    return {
        "seconds": 0.0,
        "iterations": 0,
        "loss_before": float("nan"),
        "loss_after": float("nan"),
        "ba_loss_before": float("nan"),
        "ba_loss_after": float("nan"),
        "geo_steps": 0,
        "geo_loss_before": float("nan"),
        "geo_loss_after": float("nan"),
        "guard_before": {},
        "guard_after": {},
        "pairs": 0,
        "geo_pairs": 0,
        "keyframes": [int(kf.frame_index) for kf in window],
        "max_pose_change_cm": 0.0,
        "max_pose_change_deg": 0.0,
        "reverted": False,
        "poses_moved": False,
        "map_changed": False,
        "reason": "",
        "skipped": "",
    }


def _finish(stats: dict[str, Any], t0: float, reason: str = "") -> dict[str, Any]:
    stats["skipped"] = reason
    stats["seconds"] = time.perf_counter() - t0
    if reason:
        log.info("bundle adjustment skipped: %s", reason)
    return stats


def _pairs_or_skip(
    gmap: GaussianMap, window: list[KeyframeLike], camera: Camera, ba: BAConfig, device
) -> tuple[list[tuple[int, int]], list[tuple[int, int]], str]:
    """(the render stage's directed pairs (at most ``ba.max_pairs``), the geometric stage's and
    the guard's (at most ``ba.geo_max_pairs``), "") or ([], [], why BA cannot run); the most
    co-visible first."""
    if len(window) < 2:
        return [], [], "fewer than two keyframes in the window"
    if len(gmap) == 0:
        return [], [], "the map is empty"
    overlap = covisibility(window, camera, ba.overlap_samples, device)
    geo = select_pairs(overlap, ba.min_overlap, ba.geo_max_pairs, ba.geo_partners)
    if not geo:
        return [], [], f"no keyframe pair in the window overlaps by >= {ba.min_overlap}"
    return select_pairs(overlap, ba.min_overlap, ba.max_pairs), geo, ""


@contextlib.contextmanager
def _frozen(classifier: torch.nn.Module | None) -> Iterator[None]:
    """The classifier's parameters stop requiring grad inside the block (restored after)."""
    if classifier is None:
        yield
        return
    state = [p.requires_grad for p in classifier.parameters()]
    for p in classifier.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, rg in zip(classifier.parameters(), state, strict=True):
            p.requires_grad_(rg)


@dataclass
class _Problem:
    """One BA call's variables and data: pose corrections (``quats``/``trans``, identity at
    the start) on top of ``c2w0`` and copies of the map parameters, for M window views."""

    window: list[KeyframeLike]
    pairs: list[tuple[int, int]]
    used: list[int]  # views rendered each iteration
    obs: list[KeyframeLike]  # the views' images on the device
    c2w0: list[Tensor]  # M [4, 4] float32 starting poses
    quats: list[Tensor]  # M [4] rotation corrections (requires grad)
    trans: list[Tensor]  # M [3] translation corrections, metres (requires grad)
    map_params: dict[str, Tensor]  # copies of gmap.params, written back at the end
    movable: list[int]  # views whose pose is optimised (all but the gauge; none: map only)
    views: list[DepthView]  # observed geometry for the geometric term
    geo: GeoSettings
    opt: torch.optim.Optimizer
    base_lrs: list[float]
    camera: Camera
    K: Tensor  # [3, 3]  # noqa: N815
    ba: BAConfig
    mapping: MappingConfig
    renderer: Renderer
    classifier: torch.nn.Module | None

    @classmethod
    def build(
        cls, gmap, window, pairs, views, poses, camera, ba, mapping, renderer, classifier
    ) -> _Problem:
        device = renderer.device
        # keyframes rendered each iteration: those in a pair, plus all when L_obs anchors
        # the map
        everyone = set(range(len(window))) if ba.obs_weight > 0 else set()
        used = sorted({k for p in pairs for k in p} | everyone)
        K = torch.as_tensor(camera.K, dtype=torch.float32, device=device)  # noqa: N806
        obs = [_observation(kf, device) for kf in window]
        c2w0 = [p.detach().to(device=device, dtype=torch.float32).clone() for p in poses]
        fixed = 0  # the oldest keyframe of the window anchors the gauge
        quats = [torch.tensor([1.0, 0, 0, 0], device=device, requires_grad=True) for _ in window]
        trans = [torch.zeros(3, device=device, requires_grad=True) for _ in window]
        # optimise copies of the map parameters; written back into gmap's tensors at the end
        map_params = {k: v.detach().to(device).clone() for k, v in gmap.params.items()}
        lrs = mapping.param_lrs()
        groups = []
        if _moves_map(ba):
            for k, v in map_params.items():
                v.requires_grad_(True)
                groups.append({"params": [v], "lr": lrs[k] * ba.map_lr_scale})
        movable = []
        if ba.optimise in ("poses", "both"):
            movable = [k for k in range(len(window)) if k != fixed]
            groups.append({"params": [quats[k] for k in movable], "lr": ba.lr_quat})
            groups.append({"params": [trans[k] for k in movable], "lr": ba.lr_trans})
        # FusedAdam on CPU: torch.optim's first optimiser in a process imports torch._dynamo
        # (seconds; docs/native.md, "FusedAdam"), even for a geometry-only call never stepping it
        opt = FusedAdam(groups) if device.type == "cpu" else torch.optim.Adam(groups)
        base_lrs = [g["lr"] for g in opt.param_groups]
        geo = GeoSettings(ba.occlusion_threshold_m, ba.geo_max_normal_deg, ba.geo_huber_m,
                          renderer.near)  # fmt: skip
        return cls(
            window, pairs, used, obs, c2w0, quats, trans, map_params, movable, views, geo, opt,
            base_lrs, camera, K, ba, mapping, renderer, classifier,
        )  # fmt: skip

    def objective(self) -> tuple[Tensor, Tensor, Tensor]:
        """(total, warp part, [len(used)] covered valid pixels per rendered keyframe)."""
        ba, used, obs = self.ba, self.used, self.obs
        c2ws = {k: self.c2w0[k] @ _delta_pose(self.quats[k], self.trans[k]) for k in used}
        w2cs = {k: c2w_to_w2c(c2ws[k]) for k in used}
        # one set of render inputs for all views (their gradients meet before exp / sigmoid)
        inputs = GaussianMap(self.map_params).render_inputs()
        outs = {k: self.renderer.render(*inputs, self.camera, w2cs[k]) for k in used}
        warp_loss = _warp_loss(outs, self.pairs, c2ws, w2cs, self.K, ba, self.renderer.near)
        total = warp_loss
        if ba.obs_weight > 0:
            obs_loss = sum(
                _obs_loss(outs[k], obs[k], self.mapping, self.classifier, ba.sil_threshold)
                for k in used
            )
            total = total + ba.obs_weight * obs_loss / len(used)
        if "geo" in ba.terms and ba.geo_weight > 0 and self.movable:
            total = total + ba.geo_weight * self._geo_loss(c2ws, w2cs)
        coverage = torch.stack(
            [((obs[k].depth > 0) & (outs[k].silhouette > ba.sil_threshold)).sum() for k in used]
        )
        return total, warp_loss, coverage.detach().float()

    def _geo_loss(self, c2ws: dict[int, Tensor], w2cs: dict[int, Tensor]) -> Tensor:
        """Mean Huber point-to-plane loss of the fit pixels over the pairs (metres)."""
        poses = [c2ws.get(k, self.c2w0[k]).cpu() for k in range(len(self.window))]
        res = residuals(self.views, poses, self.pairs, self.camera, self.geo)
        return huber_loss(res.r, self.geo.huber_m).to(self.K.device)

    def snapshot(self) -> tuple[list[Tensor], list[Tensor], dict[str, Tensor] | None]:
        """Copies of the corrections (and of the map, when BA moves it)."""
        maps = None
        if _moves_map(self.ba):
            maps = {k: v.detach().clone() for k, v in self.map_params.items()}
        return (
            [q.detach().clone() for q in self.quats],
            [t.detach().clone() for t in self.trans],
            maps,
        )


def _optimise(
    problem: _Problem, stats: dict[str, Any]
) -> tuple[tuple[float, float], tuple[float, float, Any] | None]:
    """Adam with cosine decay; returns ((total, warp) loss at the start, best iterate as
    (total, warp, snapshot) or None). Counts steps in ``stats["iterations"]``."""
    ba, opt, trans = problem.ba, problem.opt, problem.trans
    # Adam oscillates around an optimum it starts close to, so (like tracking) the best
    # iterate by total loss is kept, the initial state included
    best: tuple[float, float, Any] | None = None
    loss_before = (math.nan, math.nan)
    for it in range(ba.iterations + 1):
        last = it == ba.iterations
        opt.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(not last):
            loss, warp_loss, coverage = problem.objective()
        val = float(loss.detach())
        if it == 0:
            loss_before = (val, float(warp_loss.detach()))
            coverage0 = coverage
        # masked losses can be "won" by looking away from the map: an iterate that loses
        # half of some keyframe's covered pixels, or moves a keyframe by more than
        # ba.max_jump_m, has diverged and ends the optimisation
        jump = max(float(trans[k].detach().norm()) for k in range(len(problem.window)))
        diverged = bool((coverage < 0.5 * coverage0).any()) or jump > ba.max_jump_m
        if not math.isfinite(val) or diverged:
            log.warning("bundle adjustment diverged at iteration %d; stopping early", it)
            break
        if best is None or val < best[0]:
            best = (val, float(warp_loss.detach()), problem.snapshot())
        if last:
            break
        loss.backward()
        # cosine decay to 10 %: L1 minima are sharp and Adam's constant step would keep
        # hopping across them
        decay = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / max(ba.iterations, 1)))
        for group, lr0 in zip(opt.param_groups, problem.base_lrs, strict=True):
            group["lr"] = lr0 * decay
        opt.step()
        stats["iterations"] += 1
    return loss_before, best


def _moves_map(ba: BAConfig) -> bool:
    return ba.optimise in ("map", "both") and ba.map_lr_scale > 0


@torch.no_grad()
def _write_back(window, start, poses, moved, new_map, gmap: GaussianMap, stats: dict) -> None:
    """Apply the result: the moved views' ``c2w`` and the map parameters, in place; records
    the largest pose change in ``stats``."""
    for k in moved:
        new, c2w0 = poses[k], start[k]
        kf = window[k]
        dt = (new[:3, 3] - c2w0[:3, 3]).norm()
        stats["max_pose_change_cm"] = max(stats["max_pose_change_cm"], float(dt) * 100)
        stats["max_pose_change_deg"] = max(
            stats["max_pose_change_deg"], rotation_angle_deg(new, c2w0)
        )
        kf.c2w.copy_(new.to(device=kf.c2w.device, dtype=kf.c2w.dtype))
    if new_map is not None:
        for k, v in new_map.items():
            gmap.params[k].copy_(v.to(gmap.params[k].device))


def _observation(kf: KeyframeLike, device) -> KeyframeLike:
    """``kf`` with its images on ``device`` (the same object when already there)."""
    if kf.rgb.device.type == torch.device(device).type:
        return kf
    moved = copy.copy(kf)
    for name in ("rgb", "depth", "labels", "feature_target"):
        x = getattr(kf, name, None)
        if x is not None:
            setattr(moved, name, x.to(device))
    return moved


def _normalised_depth(out) -> Tensor:
    sil = out.silhouette
    return torch.where(sil > 1e-3, out.depth / sil.clamp_min(1e-3), torch.zeros_like(out.depth))


def _warp_loss(outs, pairs, c2ws, w2cs, K, ba: BAConfig, near: float) -> Tensor:  # noqa: N803
    """Mean over directed pairs of the weighted warp terms (see the module docstring)."""
    terms = set(ba.terms)
    depths = {k: _normalised_depth(o) for k, o in outs.items()}
    total = next(iter(outs.values())).depth.sum() * 0.0
    for i, j in pairs:
        oi, oj = outs[i], outs[j]
        chans = [oj.silhouette[..., None]]
        if "rgb" in terms:
            chans.append(oj.rgb)
        if "sem" in terms and oj.features.shape[-1] > 0:
            chans.append(oj.features)
        if "depth" in terms:
            chans.append(depths[j][..., None])
        target = torch.cat(chans, dim=-1)
        w = warp_to(
            depths[i],
            target,
            K,
            c2ws[i],
            w2cs[j],
            target_depth=depths[j].detach(),
            occlusion_threshold=ba.occlusion_threshold_m,
            near=near,
            src_valid=oi.silhouette.detach() > ba.sil_threshold,
        )
        mask = w.valid & (w.warped[..., 0].detach() > ba.sil_threshold)
        if not bool(mask.any()):
            continue
        c = 1
        if "rgb" in terms:
            total = total + ba.rgb_weight * l1_loss(oi.rgb, w.warped[..., c : c + 3], mask)
            c += 3
        if "sem" in terms and oj.features.shape[-1] > 0:
            f = oj.features.shape[-1]
            total = total + ba.sem_weight * l1_loss(oi.features, w.warped[..., c : c + f], mask)
            c += f
        if "depth" in terms:
            total = total + ba.depth_weight * l1_loss(w.projected_depth, w.warped[..., c], mask)
    return total / len(pairs)


def _obs_loss(out, kf: KeyframeLike, mapping: MappingConfig, classifier, sil_threshold: float):
    """A keyframe's render against its own observation with the mapping weights, over pixels
    with valid depth and silhouette above ``sil_threshold`` (as tracking does: where the map
    is thin the unnormalised rendered depth is biased short and would drag the pose)."""
    mask = (kf.depth > 0) & (out.silhouette.detach() > sil_threshold)
    loss = mapping.rgb_weight * l1_loss(out.rgb, kf.rgb, mask)
    loss = loss + mapping.depth_weight * l1_loss(out.depth, kf.depth, mask)
    labels = getattr(kf, "labels", None)
    target = getattr(kf, "feature_target", None)
    if labels is not None and target is not None and out.features.shape[-1] == target.shape[-1]:
        labelled = mask & (labels >= 0)
        loss = loss + mapping.feature_weight * l1_loss(out.features, target, labelled)
        if classifier is not None and mapping.ce_weight > 0:
            masked = torch.where(labelled, labels, torch.full_like(labels, -1))
            loss = loss + mapping.ce_weight * cross_entropy_loss(classifier(out.features), masked)
    return loss
