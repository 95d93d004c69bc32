"""The geometric term of bundle adjustment: point-to-plane residuals between observed depth maps.

For a directed pair (i, j) of views, the fit (or held-out) pixels of view i are back-projected
with i's *observed* depth, moved into camera j by ``w2c_j @ c2w_i`` and projected; j's tangent
plane there (unit normal ``N_j`` and offset ``D_j = N_j . V_j`` of its observed vertex map,
camera frame, interpolated bilinearly) gives the residual ``r = N_j . X - D_j`` (metres, along
j's surface normal). A pixel counts when it lands inside j with all four bilinear taps
valid (depth > 0, no depth edge or crease), in front of j, within ``occlusion_m`` of j's
tangent plane and with source and target normals less than ``max_normal_deg`` apart. No
render is involved: the term ties the poses to the data, not to the map, so its minimum is
where the depth maps agree (measured at the SLAM resolution in docs/bundle_adjustment.md).

:func:`gauss_newton` minimises the Huber-weighted sum over pairs for the poses alone (fixed
correspondences per step, re-associated every step, as projective ICP);
:func:`consistency` is the guard's measure on the held-out pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import c2w_to_w2c, pose_from_quaternion_translation
from sgtool.geometry.warp import backproject, pixel_to_grid

__all__ = [
    "DepthView",
    "GeoSettings",
    "Residuals",
    "consistency",
    "depth_view",
    "gauss_newton",
    "huber_loss",
    "photometric",
    "planes",
    "residuals",
]


NORMAL_BASELINE = 1  # pixels each side for the normals' differences
PLANAR_COS = 0.995  # the four taps' interpolated normal shorter than this: taps disagree


@dataclass
class GeoSettings:
    """What the residuals need of ``[ba]`` (see BAConfig): thresholds in metres / degrees."""

    occlusion_m: float = 0.05
    max_normal_deg: float = 30.0
    huber_m: float = 0.01
    near: float = 0.01


@dataclass
class DepthView:
    """One view's observed geometry, camera frame, at the SLAM resolution (dtype float64)."""

    vertices: Tensor  # [H, W, 3] back-projected observed depth, metres
    normals: Tensor  # [H, W, 3] unit normals facing the camera (0 where invalid)
    valid: Tensor  # [H, W] bool: depth > 0 and a normal (no edge among its 4 neighbours)
    fit: Tensor  # [N, 3] vertices of the fit pixels (regular grid)
    fit_normals: Tensor  # [N, 3]
    held: Tensor  # [N', 3] vertices of the held-out pixels (the grid shifted by half a step)
    held_normals: Tensor  # [N', 3]
    rgb: Tensor | None = None  # [H, W, 3] observed colour in [0, 1] (the photometric check)
    held_rgb: Tensor | None = None  # [N', 3] colour of the held-out pixels
    planes: Tensor | None = None  # [H, W, 6] what residuals() samples (see planes()); cached


def depth_view(
    depth: Tensor,
    K: Tensor,  # noqa: N803
    samples: int,
    edge_rel: float = 0.05,
    agree_deg: float = 3.0,
    rgb: Tensor | None = None,
) -> DepthView:
    """:class:`DepthView` of an observed ``depth`` [H, W] (metres, 0 = invalid).

    Normals and their validity: :func:`_normals` (no depth edge or crease nearby). Fit pixels
    lie on a grid of step ``s = round(sqrt(H W / samples))``, held-out pixels on the same grid
    shifted by ``s // 2`` in both directions (disjoint for s >= 2). With ``rgb`` [H, W, 3]
    the view also carries its observed colour, for :func:`photometric`.
    """
    d = depth.detach().to(torch.float64)
    K = K.to(torch.float64)  # noqa: N806
    h, w = d.shape
    v = backproject(d, K)
    normals, valid = _normals(d, v, edge_rel, agree_deg)
    step = max(1, round(math.sqrt(h * w / max(samples, 1))))
    fit_mask = torch.zeros_like(valid)
    fit_mask[::step, ::step] = True
    held_mask = torch.zeros_like(valid)
    held_mask[step // 2 :: step, step // 2 :: step] = True
    if step < 2:  # no room for disjoint sets: hold out nothing
        held_mask[:] = False
    fit_mask &= valid
    held_mask &= valid
    colour = held_colour = None
    if rgb is not None:
        colour = rgb.detach().cpu().to(torch.float32)
        held_colour = colour[held_mask]
    return DepthView(
        v, normals, valid, v[fit_mask], normals[fit_mask], v[held_mask], normals[held_mask],
        colour, held_colour,
    )  # fmt: skip


def _shift(x: Tensor, du: int, dv: int) -> Tensor:
    """``x`` [H, W, ...] moved so that out[v, u] = x[v + dv, u + du] (zeros outside)."""
    out = torch.zeros_like(x)
    h, w = x.shape[:2]
    ys, yd = slice(max(dv, 0), h + min(dv, 0)), slice(max(-dv, 0), h + min(-dv, 0))
    xs, xd = slice(max(du, 0), w + min(du, 0)), slice(max(-du, 0), w + min(-du, 0))
    out[yd, xd] = x[ys, xs]
    return out


def _normals(d: Tensor, v: Tensor, edge_rel: float, agree_deg: float) -> tuple[Tensor, Tensor]:
    """([H, W, 3] unit normals facing the camera, [H, W] valid) of depth ``d`` / vertices ``v``.

    A pixel is smooth when its depth and its 4 neighbours' are valid and the second difference
    along the row and the column is within ``edge_rel`` x depth (a depth edge bends the
    profile; a slanted plane, depth nearly linear over three pixels, does not, however steep).
    Normals: cross product of differences over +-``NORMAL_BASELINE`` pixels (noisy depth:
    a longer baseline, smaller angle error), averaged over the 3 x 3 neighbourhood; valid where
    every pixel of the footprint is smooth and each of the 9 unit normals is within
    ``agree_deg`` of their mean (a crease between two surfaces has a normal of neither; noisy
    depth needs a wider tolerance, at the price of a little crease bias: see
    docs/bundle_adjustment.md).
    """
    b = NORMAL_BASELINE
    ok = d > 0
    c = d
    right, left, down, up = (_shift(d, 1, 0), _shift(d, -1, 0), _shift(d, 0, 1), _shift(d, 0, -1))
    smooth = ok & (right > 0) & (left > 0) & (down > 0) & (up > 0)
    smooth &= (right + left - 2 * c).abs() <= edge_rel * c
    smooth &= (down + up - 2 * c).abs() <= edge_rel * c
    dx = _shift(v, b, 0) - _shift(v, -b, 0)
    dy = _shift(v, 0, b) - _shift(v, 0, -b)
    n = torch.linalg.cross(dx, dy)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * v).sum(-1, keepdim=True) > 0, -n, n)  # face the camera
    # every pixel the normal was built from (the baseline cross and the 3 x 3 mean) is smooth
    foot = smooth.clone()
    for du, dv in ((b, 0), (-b, 0), (0, b), (0, -b)):
        foot &= _shift(smooth, du, dv)
    total = torch.zeros_like(n)
    good = torch.ones_like(smooth)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            total = total + _shift(n, du, dv)
            good &= _shift(foot, du, dv)
    mean = total / total.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    agree = math.cos(math.radians(agree_deg))
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            good &= (_shift(n, du, dv) * mean).sum(-1) >= agree
    normals = torch.where(good[..., None], mean, torch.zeros_like(mean))
    return normals, good


@dataclass
class Residuals:
    """Point-to-plane residuals of a set of directed pairs, matched pixels only, concatenated."""

    r: Tensor  # [N] metres
    src: Tensor  # [N, 3] source points, camera i
    dst: Tensor  # [N, 3] source points moved into camera j
    normal: Tensor  # [N, 3] target normal, camera j
    i: Tensor  # [N] int64 source view of each residual
    j: Tensor  # [N] int64 target view
    landed: Tensor  # [P] per pair: source pixels that landed on valid target depth
    uv: Tensor | None = None  # [N, 2] target pixel coordinates
    point: Tensor | None = None  # [N] int64 index of the source point in its view's set


def _sample(image: Tensor, uv: Tensor, h: int, w: int) -> Tensor:
    """Bilinear sample of ``image`` [H, W, C] at pixel coordinates ``uv`` [N, 2] -> [N, C]."""
    grid = pixel_to_grid(uv, h, w)[None, None]  # [1, 1, N, 2]
    out = F.grid_sample(
        image.permute(2, 0, 1)[None], grid, mode="bilinear", align_corners=False
    )  # [1, C, 1, N]
    return out[0, :, 0].T


def planes(view: DepthView, dtype=torch.float64) -> Tensor:
    """[H, W, 6] per pixel: unit normal, plane offset n . V, depth, validity (0 / 1); computed
    once per view (every Gauss-Newton step samples it)."""
    if view.planes is None:
        offset = (view.vertices * view.normals).sum(-1, keepdim=True)
        valid = view.valid[..., None].to(offset.dtype)
        view.planes = torch.cat([view.normals, offset, view.vertices[..., 2:], valid], -1)
    return view.planes.to(dtype)


def residuals(
    views: list[DepthView],
    c2w: list[Tensor],  # [4, 4] per view (float64 for Gauss-Newton; any float dtype)
    pairs: list[tuple[int, int]],
    camera: Camera,
    settings: GeoSettings,
    held_out: bool = False,
) -> Residuals:
    """Residuals of the fit (or ``held_out``) pixels over ``pairs``, differentiable in the
    poses; one bilinear lookup per target view (all its pairs at once)."""
    dtype = c2w[0].dtype
    w2c = [c2w_to_w2c(c) for c in c2w]
    h, w = views[0].valid.shape
    cos_min = math.cos(math.radians(settings.max_normal_deg))
    out: dict[str, list[Tensor]] = {
        k: [] for k in ("r", "src", "dst", "n", "i", "j", "uv", "point")
    }
    landed = torch.zeros(len(pairs), dtype=torch.int64)
    source_of = torch.tensor([i for i, _ in pairs], dtype=torch.int64)
    by_target: dict[int, list[int]] = {}
    for p, (_, j) in enumerate(pairs):
        by_target.setdefault(j, []).append(p)
    for j, ps in by_target.items():
        xs, srcs, nsrc, owner, index = [], [], [], [], []
        for p in ps:
            i = pairs[p][0]
            pts = views[i].held if held_out else views[i].fit
            nrm = views[i].held_normals if held_out else views[i].fit_normals
            t = w2c[j] @ c2w[i]
            src = pts.to(dtype)
            xs.append(src @ t[:3, :3].T + t[:3, 3])
            srcs.append(src)
            nsrc.append(nrm.to(dtype) @ t[:3, :3].T)
            owner.append(torch.full((len(pts),), p, dtype=torch.int64))
            index.append(torch.arange(len(pts)))
        x, src, n_src, own = torch.cat(xs), torch.cat(srcs), torch.cat(nsrc), torch.cat(owner)
        idx = torch.cat(index)
        z = x[:, 2]
        zs = torch.where(z > settings.near, z, torch.ones_like(z))
        u = camera.fx * x[:, 0] / zs + camera.cx
        v = camera.fy * x[:, 1] / zs + camera.cy
        inside = (z > settings.near) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        x, src, n_src, own, idx = x[inside], src[inside], n_src[inside], own[inside], idx[inside]
        uv = torch.stack([u[inside], v[inside]], dim=-1)
        # the tangent planes (n, n . q) are interpolated, not the vertices: on a plane all four
        # taps agree and the residual is exact wherever the point lands in the cell (bilinear
        # vertices sag off a slanted plane: 0.8 mm at 80x60 in the unit test)
        smp = _sample(planes(views[j], dtype), uv, h, w)
        n, d, qz, ok = smp[:, :3], smp[:, 3], smp[:, 4], smp[:, 5] > 1.0 - 1e-6
        landed.index_add_(0, own[ok], torch.ones_like(own[ok]))
        norm = n.norm(dim=-1).clamp_min(1e-12)
        ok = ok & (norm >= PLANAR_COS)  # the four taps lie on one surface
        n, d = n / norm[:, None], d / norm
        r = (x * n).sum(-1) - d
        # occluded or unmatched: the point is off j's tangent plane (not "off j's depth along
        # the ray", which on a slanted wall is many times the pose error and dropped the very
        # pixels that pin the slide along it), or the surfaces face different ways
        ok = ok & (r.abs() <= settings.occlusion_m) & (qz > 0)
        ok = ok & ((n_src * n).sum(-1) >= cos_min)
        out["r"].append(r[ok])
        out["src"].append(src[ok])
        out["dst"].append(x[ok])
        out["n"].append(n[ok])
        out["i"].append(source_of[own[ok]])
        out["j"].append(torch.full((int(ok.sum()),), j, dtype=torch.int64))
        out["uv"].append(uv[ok].detach())
        out["point"].append(idx[ok])
    if not by_target:
        e = torch.zeros(0, dtype=dtype)
        e3 = torch.zeros(0, 3, dtype=dtype)
        ei = torch.zeros(0, dtype=torch.int64)
        return Residuals(e, e3, e3, e3, ei, ei, landed, torch.zeros(0, 2, dtype=dtype), ei)
    cat = {k: torch.cat(v) for k, v in out.items()}
    return Residuals(
        cat["r"], cat["src"], cat["dst"], cat["n"], cat["i"], cat["j"], landed, cat["uv"],
        cat["point"],
    )  # fmt: skip


def huber_loss(r: Tensor, delta: float) -> Tensor:
    """Mean Huber loss of residuals ``r`` (metres), scaled to metres (delta / 2 at |r| = delta)."""
    if r.numel() == 0:
        return r.sum()
    a = r.abs()
    return torch.where(a <= delta, 0.5 * a * a / delta, a - 0.5 * delta).mean()


def _exp(xi: Tensor) -> Tensor:
    """[4, 4] pose of a twist ``xi`` = (omega, v) [6] (rotation vector, translation)."""
    omega, v = xi[:3], xi[3:]
    angle = omega.norm()
    if float(angle) < 1e-15:
        q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=xi.dtype)
    else:
        q = torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * omega / angle])
    return pose_from_quaternion_translation(q, v)


def gauss_newton(
    views: list[DepthView],
    c2w: list[Tensor],
    pairs: list[tuple[int, int]],
    camera: Camera,
    settings: GeoSettings,
    iterations: int,
    fixed: int = 0,
    final_loss: bool = True,
) -> tuple[list[Tensor], dict[str, float]]:
    """Refine the poses (all but ``fixed``, the gauge) on the fit pixels' residuals.

    Each step re-associates every pair, weights residuals by Huber (IRLS) and solves the
    damped normal equations for camera-frame twists ``c2w_k <- c2w_k exp(xi_k)``. Jacobians
    with the correspondence fixed: d r / d(omega_i, v_i) = (p x n', n') with n' = R_ji^T n,
    d r / d(omega_j, v_j) = (-(x x n), -n), p in camera i, x and n in camera j.

    Returns:
        the new [4, 4] float64 poses and ``{"loss_before", "loss_after", "steps"}`` (mean
        Huber loss of the fit residuals at the start and at the end, metres; with
        ``final_loss=False`` "the end" is before the last step, which saves one association
        of every pair and leaves the poses the same).
    """
    poses = [c.detach().to(torch.float64).clone() for c in c2w]
    m = len(poses)
    info = {"loss_before": math.nan, "loss_after": math.nan, "steps": 0}
    for it in range(iterations + 1):
        if it == iterations and it > 0 and not final_loss:
            break
        res = residuals(views, poses, pairs, camera, settings)
        loss = float(huber_loss(res.r, settings.huber_m)) if res.r.numel() else math.nan
        if it == 0:
            info["loss_before"] = loss
        info["loss_after"] = loss
        if it == iterations or res.r.numel() == 0 or m < 2:
            break
        a = res.r.abs()
        wts = torch.where(a <= settings.huber_m, torch.ones_like(a), settings.huber_m / a)
        r_ji = _relative_rotations(poses, res.i, res.j)  # [N, 3, 3]
        n_src = torch.einsum("nki,nk->ni", r_ji, res.normal)  # R_ji^T n
        ja = torch.cat([torch.linalg.cross(res.src, n_src), n_src], -1)  # [N, 6] wrt view i
        jb = torch.cat([-torch.linalg.cross(res.dst, res.normal), -res.normal], -1)  # view j
        hess = torch.zeros(m, m, 6, 6, dtype=torch.float64)
        grad = torch.zeros(m, 6, dtype=torch.float64)
        wa, wb = ja * wts[:, None], jb * wts[:, None]
        grad.index_add_(0, res.i, wa * res.r[:, None])
        grad.index_add_(0, res.j, wb * res.r[:, None])
        flat = hess.view(m * m, 6, 6)
        flat.index_add_(0, res.i * m + res.i, wa[:, :, None] * ja[:, None, :])
        flat.index_add_(0, res.j * m + res.j, wb[:, :, None] * jb[:, None, :])
        flat.index_add_(0, res.i * m + res.j, wa[:, :, None] * jb[:, None, :])
        flat.index_add_(0, res.j * m + res.i, wb[:, :, None] * ja[:, None, :])
        free = [k for k in range(m) if k != fixed]
        big = hess[free][:, free].permute(0, 2, 1, 3).reshape(6 * len(free), 6 * len(free))
        g = grad[free].reshape(-1)
        # Levenberg damping with a floor: a direction the pairs do not constrain (a planar
        # scene's in-plane slide) has a near-zero curvature and must not take a long step on
        # rounding noise
        diag = big.diagonal()
        damp = 1e-4 * diag + 1e-4 * float(diag.mean()) + 1e-12
        step = -torch.linalg.solve(big + torch.diag(damp), g)
        for n_k, k in enumerate(free):
            poses[k] = poses[k] @ _exp(step[6 * n_k : 6 * n_k + 6])
        info["steps"] += 1
        if float(step.abs().max()) < 1e-7:  # radians / metres: converged
            res = residuals(views, poses, pairs, camera, settings)
            info["loss_after"] = float(huber_loss(res.r, settings.huber_m))
            break
    return poses, info


def _relative_rotations(poses: list[Tensor], i: Tensor, j: Tensor) -> Tensor:
    """[N, 3, 3] rotation of ``w2c_j @ c2w_i`` per residual."""
    rots = torch.stack([c[:3, :3] for c in poses])  # [M, 3, 3] c2w rotations
    return rots[j].transpose(-1, -2) @ rots[i]


@torch.no_grad()
def consistency(
    views: list[DepthView],
    c2w: list[Tensor],
    pairs: list[tuple[int, int]],
    camera: Camera,
    settings: GeoSettings,
    inlier_m: float,
) -> dict[str, float]:
    """The guard's measure over the *held-out* pixels of every pair (no objective uses them).

    Returns ``{"inlier_share", "residual_mm", "landed"}``: of the held-out pixels that land
    on valid target depth, the share whose point-to-plane residual passes the gates and is
    below ``inlier_m``; the mean of min(|r|, ``inlier_m``) over the landed pixels, a pixel that
    fails the gates counting ``inlier_m`` (millimetres); and how many landed. Views built
    with ``rgb`` add :func:`photometric`'s ``rgb_l1`` and ``matched`` (same residuals).
    """
    poses = [c.detach().to(torch.float64) for c in c2w]
    res = residuals(views, poses, pairs, camera, settings, held_out=True)
    landed = int(res.landed.sum())
    a = res.r.abs()
    inliers = int((a < inlier_m).sum())
    trunc = float(a.clamp_max(inlier_m).sum()) + inlier_m * (landed - a.numel())
    out = {
        "inlier_share": inliers / landed if landed else math.nan,
        "residual_mm": 1000.0 * trunc / landed if landed else math.nan,
        "landed": float(landed),
    }
    if all(v.rgb is not None for v in views):
        out.update(_colour_agreement(views, res))
    return out


@torch.no_grad()
def photometric(
    views: list[DepthView],
    c2w: list[Tensor],
    pairs: list[tuple[int, int]],
    camera: Camera,
    settings: GeoSettings,
) -> dict[str, float]:
    """Colour agreement of the *held-out* pixels through the poses: independent of the
    geometric objective (which never reads colour) and of the map (no render).

    Every held-out pixel of view i that matches in view j (the gates of :func:`residuals`)
    is compared with j's observed colour there (bilinear): ``{"rgb_l1", "matched"}``, the mean
    absolute colour difference over channels and matches, and how many matched. Needs views
    built with ``rgb`` (NaN otherwise).
    """
    if any(v.rgb is None for v in views):
        return {"rgb_l1": math.nan, "matched": 0.0}
    poses = [c.detach().to(torch.float64) for c in c2w]
    return _colour_agreement(views, residuals(views, poses, pairs, camera, settings, True))


def _colour_agreement(views: list[DepthView], res: Residuals) -> dict[str, float]:
    """``{"rgb_l1", "matched"}`` of held-out residuals ``res`` (see :func:`photometric`)."""
    if res.r.numel() == 0:
        return {"rgb_l1": math.nan, "matched": 0.0}
    h, w = views[0].valid.shape
    sizes = torch.tensor([len(v.held_rgb) for v in views])
    offset = torch.cumsum(sizes, 0) - sizes
    own = torch.cat([v.held_rgb for v in views])[offset[res.i] + res.point]  # [N, 3]
    total = 0.0
    for j in sorted(set(res.j.tolist())):
        sel = res.j == j
        seen = _sample(views[j].rgb, res.uv[sel].to(torch.float32), h, w)  # [n, 3]
        total += float((seen - own[sel]).abs().mean(-1).sum())
    return {"rgb_l1": total / res.r.numel(), "matched": float(res.r.numel())}
