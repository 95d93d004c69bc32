"""Tiled pure-torch renderer: the reference backend and the oracle for the faster ones.

Algorithm (CPU or CUDA, whatever device the inputs live on):

1. Project the Gaussians (:func:`sgtool.render.projection.project_gaussians`), keep the visible
   ones and order them by camera depth (stable argsort, ties by index).
2. Bin them into 16x16 pixel tiles: every Gaussian is paired with each tile its 3-sigma pixel box
   touches; the pairs are sorted by (tile, depth rank), which gives every tile its own
   front-to-back list.
3. Tiles are grouped (largest lists first) into chunks whose padded work
   ``tiles x 256 x K`` stays under a memory budget. Alphas are evaluated only at the
   (pixel, Gaussian) entries inside each pair's pixel box and scattered into the chunk's
   ``[tiles, 256, K]`` layout; a custom autograd function (:class:`_Composite`) then does the
   transmittance product, the early stop and one batched matmul that composites rgb,
   features, depth and silhouette in the same pass, with a hand-written backward that keeps
   only sparse per-entry tensors and the channels. A single tile's list is never
   split, so one chunk holds at least one whole tile.
4. Memory: what autograd keeps per chunk is O(entries) (sparse alphas and weights, indices,
   the per-entry projection terms) plus the chunk's [K, C] channel lists; the
   ``[tiles, 256, K]`` tensors exist only transiently inside one chunk's forward or backward,
   so the transient peak is bounded by the chunk budget, not by the image size.

Because a Gaussian only touches pixels inside its 3-sigma ellipse, the result does not depend
on the tiling and equals :func:`sgtool.render.dense.render_dense` to float precision. Pixels of
the last tile row/column that lie outside the image are computed on padding and cropped; no
out-of-bounds read happens.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.render.projection import project_gaussians
from sgtool.render.types import ALPHA_MAX, ALPHA_MIN, POWER_MAX, T_MIN, TILE, RenderOutput

#: bytes of one padded [tiles, 256, K] float tensor per chunk; a few such tensors exist at once
#: inside one chunk's forward or backward, so this sets the transient memory of a render
CHUNK_BUDGET_BYTES = 64 * 2**20
#: slack (pixels) added to each 3-sigma box so rounding never drops a pixel the ellipse covers
_BOX_EPS = 1e-3


def render_reference(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    rgb: Tensor,  # [N, 3]
    opacity: Tensor,  # [N] in [0, 1]
    features: Tensor,  # [N, F]
    camera: Camera,
    w2c: Tensor,  # [4, 4] world-to-camera
    near: float = 0.01,
    chunk_budget_bytes: int = CHUNK_BUDGET_BYTES,
) -> RenderOutput:
    """Tiled torch rendering with the contract of :mod:`sgtool.render.types`.

    Args and Returns as :func:`sgtool.render.render` (inputs already validated there;
    ``features`` is [N, F] with F possibly 0). ``chunk_budget_bytes`` caps the padded
    per-chunk work; smaller values use less memory and more Python iterations.
    """
    H, W = camera.height, camera.width  # noqa: N806
    F = features.shape[1]  # noqa: N806
    C = 3 + F + 2  # rgb, features, depth, silhouette  # noqa: N806
    device, dtype = means.device, means.dtype
    proj = project_gaussians(means, radii, camera, w2c, near)

    idx = torch.nonzero(proj.visible).squeeze(1)
    order = idx[torch.argsort(proj.depth[idx], stable=True)]
    uv = proj.uv[order]  # [M, 2]
    sig = proj.sigma[order]  # [M, 2]
    opa = opacity[order]  # [M]
    chan = torch.cat(
        [rgb[order], features[order], proj.depth[order, None], torch.ones_like(opa)[:, None]], 1
    )  # [M, C]

    ntx, nty = -(-W // TILE), -(-H // TILE)
    n_tiles = ntx * nty
    box = _pixel_boxes(uv.detach(), sig.detach(), W, H)
    tile_of_pair, gauss_of_pair = _bin_pairs(box, ntx)
    counts = torch.bincount(tile_of_pair, minlength=n_tiles)
    k_of_pair = (
        torch.arange(tile_of_pair.shape[0], device=device)
        - (torch.cumsum(counts, 0) - counts)[tile_of_pair]
    )

    # chunks of tiles, longest lists first, so a chunk's padding to its first tile's K is small
    tile_order = torch.argsort(counts, descending=True, stable=True)
    sorted_counts = counts[tile_order].tolist()
    bytes_per = torch.finfo(dtype).bits // 8
    chunks = []  # (first position in tile_order, number of tiles, K)
    i = 0
    while i < n_tiles and sorted_counts[i] > 0:
        K = sorted_counts[i]  # noqa: N806
        n = max(1, min(n_tiles - i, chunk_budget_bytes // (TILE * TILE * K * bytes_per)))
        n = sum(1 for c in sorted_counts[i : i + n] if c > 0)
        chunks.append((i, n, K))
        i += n
    # pairs regrouped by chunk: (position of their tile in tile_order, depth rank)
    pos_of_tile = torch.empty_like(tile_order)
    pos_of_tile[tile_order] = torch.arange(n_tiles, device=device)
    regroup = torch.argsort(pos_of_tile[tile_of_pair], stable=True)
    tile_of_pair, gauss_of_pair = tile_of_pair[regroup], gauss_of_pair[regroup]
    k_of_pair = k_of_pair[regroup]
    pairs_per_tile = counts[tile_order].cumsum(0)

    ids_all, vals_all = [], []
    for first, n, K in chunks:  # noqa: N806
        tiles = tile_order[first : first + n]
        p0 = int(pairs_per_tile[first - 1]) if first > 0 else 0
        p1 = int(pairs_per_tile[first + n - 1])
        # (pixel, Gaussian) entries of this chunk: each pair's pixel box cut to its tile
        pair, lane = _pair_pixels(box, tile_of_pair[p0:p1], gauss_of_pair[p0:p1], ntx)
        pair = pair + p0
        g_ent = gauss_of_pair[pair]
        tile_ent = tile_of_pair[pair]
        flat = ((pos_of_tile[tile_ent] - first) * (TILE * TILE) + lane) * K + k_of_pair[pair]
        pix_u = ((tile_ent % ntx) * TILE + lane % TILE).to(dtype)
        pix_v = ((tile_ent // ntx) * TILE + lane // TILE).to(dtype)
        # Gaussian of every (tile, k) slot of this chunk, padding -> any (its weight is 0)
        g_slot = torch.zeros(n * K, dtype=torch.long, device=device)
        g_slot[(pos_of_tile[tile_of_pair[p0:p1]] - first) * K + k_of_pair[p0:p1]] = gauss_of_pair[
            p0:p1
        ]
        args = (
            uv[g_ent],
            sig[g_ent],
            opa[g_ent],
            pix_u,
            pix_v,
            flat,
            chan[g_slot].reshape(n, K, C),
        )
        out = _composite_chunk(*args, n, K)
        ids_all.append(tiles)
        vals_all.append(out)

    if vals_all:
        ids = torch.cat(ids_all)
        vals = torch.cat(vals_all)
    else:  # nothing visible: keep the (all-zero) output connected to the inputs' graph
        ids = torch.zeros(0, dtype=torch.long, device=device)
        vals = chan[:0, None, :].expand(0, TILE * TILE, C)
    img = vals.new_zeros((n_tiles, TILE * TILE, C)).index_copy(0, ids, vals)
    img = img.reshape(nty, ntx, TILE, TILE, C).permute(0, 2, 1, 3, 4)
    img = img.reshape(nty * TILE, ntx * TILE, C)[:H, :W]
    return RenderOutput(
        rgb=img[..., :3],
        depth=img[..., 3 + F],
        silhouette=img[..., 4 + F],
        features=img[..., 3 : 3 + F],
        radii_px=proj.radii_px,
        visible=proj.visible,
    )


def _pixel_boxes(uv: Tensor, sig: Tensor, width: int, height: int) -> Tensor:
    """[M, 4] inclusive pixel box (u0, u1, v0, v1) of each 3-sigma ellipse, clipped to the
    image; empty boxes have u0 > u1 or v0 > v1."""
    ext = (2.0 * POWER_MAX) ** 0.5 * sig + _BOX_EPS
    lo = torch.ceil(uv - ext)
    hi = torch.floor(uv + ext)
    u0 = lo[:, 0].clamp(min=0, max=width).long()
    u1 = hi[:, 0].clamp(min=-1, max=width - 1).long()
    v0 = lo[:, 1].clamp(min=0, max=height).long()
    v1 = hi[:, 1].clamp(min=-1, max=height - 1).long()
    return torch.stack([u0, u1, v0, v1], 1)


def _bin_pairs(box: Tensor, ntx: int) -> tuple[Tensor, Tensor]:
    """(tile id, Gaussian index) of every tile a pixel box touches, sorted by
    (tile, Gaussian index); the index is the depth rank because the Gaussians are depth-ordered."""
    device = box.device
    u0, u1, v0, v1 = box.unbind(1)
    ok = (u0 <= u1) & (v0 <= v1)
    tx0, ty0 = u0 // TILE, v0 // TILE
    nx = torch.where(ok, u1 // TILE - tx0 + 1, torch.zeros_like(tx0))
    ny = torch.where(ok, v1 // TILE - ty0 + 1, torch.zeros_like(ty0))
    n_pairs = nx * ny
    gauss = torch.repeat_interleave(torch.arange(box.shape[0], device=device), n_pairs)
    local = (
        torch.arange(gauss.shape[0], device=device) - (torch.cumsum(n_pairs, 0) - n_pairs)[gauss]
    )
    nxg = nx[gauss]
    tile = (ty0[gauss] + local // nxg) * ntx + tx0[gauss] + local % nxg
    perm = torch.argsort(tile * max(box.shape[0], 1) + gauss)
    return tile[perm], gauss[perm]


def _pair_pixels(box: Tensor, tile: Tensor, gauss: Tensor, ntx: int) -> tuple[Tensor, Tensor]:
    """Pixels of each (tile, Gaussian) pair: the Gaussian's pixel box cut to the tile.

    Returns (pair index [E], lane 0..255 inside the tile [E]), grouped by pair in pair order."""
    device = box.device
    b = box[gauss]
    tu, tv = (tile % ntx) * TILE, (tile // ntx) * TILE
    u0 = torch.maximum(b[:, 0], tu)
    u1 = torch.minimum(b[:, 1], tu + TILE - 1)
    v0 = torch.maximum(b[:, 2], tv)
    v1 = torch.minimum(b[:, 3], tv + TILE - 1)
    nu = u1 - u0 + 1
    n_ent = nu * (v1 - v0 + 1)
    pair = torch.repeat_interleave(torch.arange(tile.shape[0], device=device), n_ent)
    local = torch.arange(pair.shape[0], device=device) - (torch.cumsum(n_ent, 0) - n_ent)[pair]
    nup = nu[pair]
    lane = (v0[pair] - tv[pair] + local // nup) * TILE + (u0[pair] - tu[pair] + local % nup)
    return pair, lane


def _composite_chunk(
    uv: Tensor,  # [E, 2] centre of the Gaussian of each (pixel, Gaussian) entry, pixels
    sig: Tensor,  # [E, 2] its sigmas, pixels
    opa: Tensor,  # [E] its opacity
    pu: Tensor,  # [E] the entry's pixel u
    pv: Tensor,  # [E] the entry's pixel v
    flat: Tensor,  # [E] position of the entry in the chunk's [T, 256, K] layout
    chan: Tensor,  # [T, K, C] channels of each tile's depth-ordered list
    n_tiles: int,
    k_max: int,
) -> Tensor:
    """Front-to-back compositing of one chunk of tiles -> [T, 256, C].

    Alphas are evaluated only on the entries (pixels inside each Gaussian's 3-sigma box), then
    laid out densely per tile for the transmittance product and the channel matmul."""
    du = (pu - uv[:, 0]) / sig[:, 0]
    dv = (pv - uv[:, 1]) / sig[:, 1]
    power = 0.5 * (du * du + dv * dv)
    a = torch.clamp(opa * torch.exp(-power), max=ALPHA_MAX)
    a = torch.where((power <= POWER_MAX) & (a >= ALPHA_MIN), a, torch.zeros_like(a))
    return _Composite.apply(a, flat, chan, n_tiles, k_max)  # [T, 256, C]


def _dense_alpha(a: Tensor, flat: Tensor, n_tiles: int, k_max: int) -> Tensor:
    alpha = a.new_zeros(n_tiles * TILE * TILE * k_max)
    alpha[flat] = a
    return alpha.view(n_tiles, TILE * TILE, k_max)


def _weights(alpha: Tensor) -> Tensor:
    """Front-to-back weights w = alpha * T of [T, P, K] alphas (K in depth order), where T is
    the transmittance before each entry; 0 from the entry that would bring the transmittance
    below T_MIN on (early termination)."""
    t_incl = torch.cumprod(1.0 - alpha, dim=2)
    stop = t_incl < T_MIN
    t_excl = torch.cat([torch.ones_like(t_incl[:, :, :1]), t_incl[:, :, :-1]], dim=2)
    del t_incl
    return t_excl.mul_(alpha).masked_fill_(stop, 0.0)


class _Composite(torch.autograd.Function):
    """out[t, p] = sum_k w[t, p, k] chan[t, k] with w = alpha_k prod_{j<k} (1 - alpha_j),
    cut at T_MIN, where alpha is the sparse entries ``a`` scattered to ``flat`` in a zero
    [T, 256, K] layout. The hand-written backward keeps only sparse tensors (``a``, the
    entries' weights, ``flat``) and ``chan``: O(entries), not O(T x 256 x K).

    With g = dL/dw = grad_out @ chan^T and S_k = sum_{j>k} w_j g_j, for an entry with alpha > 0:
    dL/dalpha_k = keep_k T_k g_k - S_k / (1 - alpha_k) = w_k g_k / alpha_k - S_k / (1 - alpha_k)
    (alpha <= 0.99, so no division by 0; entries with alpha = 0 were cut and get no gradient;
    after the early stop w = 0 and S = 0, so the gradient is 0 there as well).
    """

    @staticmethod
    def forward(ctx, a: Tensor, flat: Tensor, chan: Tensor, n_tiles: int, k_max: int) -> Tensor:
        weight = _weights(_dense_alpha(a, flat, n_tiles, k_max))
        ctx.save_for_backward(a, weight.view(-1)[flat], flat, chan)
        ctx.layout = (n_tiles, k_max)
        return torch.bmm(weight, chan)

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # noqa: ANN205 - autograd protocol
        a, w, flat, chan = ctx.saved_tensors
        weight = _dense_alpha(w, flat, *ctx.layout)  # the forward's weights, rebuilt
        grad_out = grad_out.contiguous()
        grad_chan = torch.bmm(weight.transpose(1, 2), grad_out) if ctx.needs_input_grad[2] else None
        grad_a = None
        if ctx.needs_input_grad[0]:
            wg = torch.bmm(grad_out, chan.transpose(1, 2)).mul_(weight)  # w * dL/dw
            del weight
            # S_k = sum_{j>k} wg_j = total - inclusive prefix sum
            suffix = torch.cumsum(wg, 2).neg_().add_(wg.sum(2, keepdim=True)).view(-1)[flat]
            wg_e = wg.view(-1)[flat]
            del wg
            used = a > 0
            a_safe = torch.where(used, a, torch.ones_like(a))
            grad_a = torch.where(used, wg_e / a_safe - suffix / (1.0 - a), torch.zeros_like(a))
        return grad_a, None, grad_chan, None, None
