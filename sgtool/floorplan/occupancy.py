"""A top-down semantic occupancy grid from a run (``sgtool floorplan``). World z is up.

1. Surface points: the map is rendered at the run's frames (estimated poses, at most
   ``max_views`` of them, at the run's resolution): pixels with silhouette > 0.5 give a point
   at the normalised depth D / S and a label (classifier of the rendered feature E / S);
   pixels behind a 4-neighbour by more than ``edge_jump`` x their depth are dropped: at a
   silhouette they blend foreground and background ("flying pixels"); the foreground's
   edge pixels stay. With
   ``occupied_from = "gaussians"`` the occupied cells come from the Gaussian centres
   (opacity >= ``min_opacity``) and their classifier labels instead.
2. Floor height: the median z of the points labelled ``floor``; a run without floor labels
   (``--semantics none``, TUM, SUN3D) takes the dominant horizontal plane below the cameras
   (:mod:`sgtool.floorplan.floor`; a world frame that is not z-up is rotated so the plane is
   level), else the 2nd percentile of all points' z. ``band`` is measured from it.
3. Occupied: a cell holding at least ``min_hits`` points with z in the band (points labelled
   ``floor`` do not count: they are blends at the floor's edges; without labels every point
   in the band counts).
   Free: not occupied, and crossed by a camera ray (every ``ray_stride``-th pixel, sampled
   every resolution / 2 from the camera to one cell short of the surface, below the band's
   top) or holding points below the band (observed floor). Unknown: the rest.
4. Semantic: occupied cells take the most frequent label of their in-band points; free cells
   the most frequent label of their below-band points (floor, rug), else the floor class, else
   -1; unknown cells -1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgtool.errors import ConfigError, RunFolderError
from sgtool.floorplan.grid import Grid, border_phase, check_resolution
from sgtool.floorplan.rosmap import CODE_FREE, CODE_OCCUPIED, CODE_UNKNOWN
from sgtool.run_folder import Run

SOURCES = ("views", "gaussians")


@dataclass
class FloorplanOptions:
    """``sgtool floorplan`` options (metres)."""

    resolution: float = 0.05  # cell edge
    band: tuple[float, float] = (0.1, 1.8)  # heights above the floor that block a robot
    occupied_from: str = "views"  # "views" (rendered surface) or "gaussians" (centres)
    min_hits: int = 2  # points in a cell's band to call it occupied
    min_opacity: float = 0.1  # Gaussians below this opacity are ignored
    max_views: int = 100  # frames rendered (evenly spread over the run)
    ray_stride: int = 2  # every n-th pixel row and column casts a free-space ray
    spill_ratio: float = 4.0  # drop cells between a surface this much denser and unknown space
    edge_jump: float = 0.05  # drop pixels whose depth jumps by more than this share to a neighbour
    backend: str = "auto"  # render backend

    def check(self) -> None:
        check_resolution(self.resolution)
        lo, hi = self.band
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfigError(f"--height-band must be LOW,HIGH with LOW < HIGH; got {lo},{hi}")
        if self.occupied_from not in SOURCES:
            raise ConfigError(
                f"unknown --occupied-from {self.occupied_from!r}; use one of {', '.join(SOURCES)}"
            )
        if self.min_hits < 1 or self.max_views < 1 or self.ray_stride < 1:
            raise ConfigError("--min-hits, max_views and ray_stride must be >= 1")


@dataclass
class Floorplan:
    """The grid and its layers (image order, see :mod:`sgtool.floorplan.grid`)."""

    grid: Grid
    codes: np.ndarray  # [rows, cols] int8: -1 unknown, 0 free, 100 occupied
    semantic: np.ndarray  # [rows, cols] int64 class id, -1 unknown
    floor_z: float  # metres
    band: tuple[float, float]  # metres above floor_z
    class_names: list[str] | None
    class_colors: list[tuple[int, int, int]] | None
    counts: dict[str, int] = field(default_factory=dict)
    floor_from: str = "labels"  # labels | plane | lowest points
    world_to_plan: np.ndarray | None = None  # [3, 3] rotation when the plan is not world xy


@dataclass
class SurfacePoints:
    """Points on the mapped surface with labels (-1 = none) and the rays that saw them."""

    points: np.ndarray  # [P, 3] metres
    labels: np.ndarray  # [P] int64
    ray_origins: np.ndarray  # [R, 3] camera centres
    ray_ends: np.ndarray  # [R, 3] surface points


def view_indices(n_frames: int, max_views: int) -> np.ndarray:
    """Up to ``max_views`` frame indices spread evenly over 0..n_frames-1."""
    if n_frames <= max_views:
        return np.arange(n_frames)
    return np.unique(np.round(np.linspace(0, n_frames - 1, max_views)).astype(np.int64))


def render_surface(run: Run, options: FloorplanOptions, device: str = "cpu") -> SurfacePoints:
    """Render the run's map at its frames -> surface points, labels and rays (step 1)."""
    import torch

    from sgtool.render import Renderer

    gmap = run.map.to(device)
    cam = run.camera
    renderer = Renderer.resolve(options.backend, gmap.device)
    means = gmap.means
    clf = run.classifier.to(device) if run.classifier is not None else None
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    dirs = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    stride = np.zeros(u.shape, dtype=bool)
    stride[:: options.ray_stride, :: options.ray_stride] = True
    pts, labs, ro, re = [], [], [], []
    with torch.no_grad():
        for k in view_indices(len(run.c2w), options.max_views):
            c2w = run.c2w[k]
            w2c = torch.as_tensor(np.linalg.inv(c2w), dtype=means.dtype, device=means.device)
            out = renderer.render_map(gmap, cam, w2c, features=run.classifier is not None)
            sil = out.silhouette
            keep = (sil > 0.5).cpu().numpy()
            depth = (out.depth / sil.clamp_min(1e-6)).cpu().numpy().astype(np.float64)
            keep &= (depth > 0) & ~depth_edges(depth, options.edge_jump)
            if clf is not None:
                e = out.features / sil.clamp_min(1e-6)[..., None]
                lab = clf(e.float()).argmax(-1).cpu().numpy()
            else:
                lab = np.full(depth.shape, -1, dtype=np.int64)
            pc = dirs[keep] * depth[keep][:, None]
            pw = pc @ c2w[:3, :3].T + c2w[:3, 3]
            pts.append(pw)
            labs.append(lab[keep].astype(np.int64))
            sel = stride[keep]
            re.append(pw[sel])
            ro.append(np.broadcast_to(c2w[:3, 3], (int(sel.sum()), 3)))
    cat = lambda a, n: np.concatenate(a) if a else np.zeros((0, n))  # noqa: E731
    return SurfacePoints(
        cat(pts, 3), cat(labs, 0).astype(np.int64).reshape(-1), cat(ro, 3), cat(re, 3)
    )


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """[H, W] bool: pixels *behind* a 4-neighbour by more than ``jump`` x their depth.

    At a silhouette the mixed foreground / background pixels ("flying pixels") and the
    background pixels next to it are farther than their foreground neighbour, so they are
    dropped; the foreground's own edge pixels are kept (dropping them too, as a two-sided
    test does, loses an object's outermost pixel, 1-3 cm at 1-4 m, and with it the floor-plan
    cells its sides reach into)."""
    d = np.pad(depth, 1, mode="edge")
    c = d[1:-1, 1:-1]
    behind = np.zeros_like(c)
    for n in (d[:-2, 1:-1], d[2:, 1:-1], d[1:-1, :-2], d[1:-1, 2:]):
        behind = np.maximum(behind, np.where(n > 0, c - n, 0.0))
    return behind > jump * c


def gaussian_points(run: Run, min_opacity: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres [N, 3] of the Gaussians with opacity >= min_opacity and their labels [N]."""
    keep = run.map.opacity.detach().cpu().numpy() >= min_opacity
    pts = run.map.means.detach().cpu().numpy().astype(np.float64)[keep]
    lab = run.labels_of_gaussians()
    lab = np.full(len(pts), -1, dtype=np.int64) if lab is None else lab[keep].astype(np.int64)
    return pts, lab


def floor_from_labels(
    points: np.ndarray, labels: np.ndarray, class_names: list[str] | None
) -> float | None:
    """Median z of the points labelled ``floor`` (metres); None with fewer than 10."""
    names = [n.lower() for n in (class_names or [])]
    if "floor" in names:
        m = labels == names.index("floor")
        if m.sum() >= 10:
            return float(np.median(points[m, 2]))
    return None


#: a floor plane tilted less than this from world z is taken as level (no rotation)
LEVEL_TOL_DEG = 2.0


def level_floor(pts: np.ndarray, lab: np.ndarray, run: Run) -> tuple[float, str, np.ndarray | None]:
    """(floor height, how it was found, world-to-plan rotation or None) for ``pts`` [P, 3]."""
    from sgtool.floorplan.floor import find_floor, rotation_to_z

    z = floor_from_labels(pts, lab, run.class_names) if run.classifier is not None else None
    if z is not None:
        return z, "labels", None
    plane = find_floor(pts, run.c2w)
    if plane is None:
        return float(np.percentile(pts[:, 2], 2)), "lowest points", None
    if np.degrees(np.arccos(np.clip(plane.normal[2], -1, 1))) <= LEVEL_TOL_DEG:
        on = np.abs(pts @ plane.normal - plane.offset) < 0.02
        return float(np.median(pts[on, 2])), "plane", None
    return plane.offset, "plane", rotation_to_z(plane.normal)


def _majority(rows: np.ndarray, cols: np.ndarray, labels: np.ndarray, shape) -> np.ndarray:
    """[rows, cols] most frequent label per cell (-1 where no labelled point falls)."""
    out = np.full(shape, -1, dtype=np.int64)
    ok = labels >= 0
    if not ok.any():
        return out
    cell = rows[ok] * shape[1] + cols[ok]
    lab = labels[ok]
    n_cls = int(lab.max()) + 1
    counts = np.bincount(cell * n_cls + lab, minlength=shape[0] * shape[1] * n_cls)
    counts = counts.reshape(shape[0], shape[1], n_cls)
    best = counts.argmax(-1)
    return np.where(counts.max(-1) > 0, best, -1)


def _spill(hits: np.ndarray, occupied: np.ndarray, free: np.ndarray, ratio: float) -> np.ndarray:
    """[rows, cols] bool: occupied cells that are a dense surface's noise spilling past it.

    Such a cell has a 4-neighbour with at least ``ratio`` x its points and, on the opposite
    side, a cell that is neither occupied nor free (space no ray reached: behind a wall).
    An object's sliver edge cell has free floor on its far side and stays."""
    p_hits = np.pad(hits, 1)
    p_known = np.pad(occupied | free, 1)
    h, w = hits.shape
    out = np.zeros(hits.shape, dtype=bool)
    for dr, dc in ((0, 1), (1, 0)):
        for sgn in (1, -1):
            r0, c0 = 1 + sgn * dr, 1 + sgn * dc  # the dense neighbour
            r1, c1 = 1 - sgn * dr, 1 - sgn * dc  # the opposite one
            dense = p_hits[r0 : r0 + h, c0 : c0 + w] >= ratio * hits
            unknown = ~p_known[r1 : r1 + h, c1 : c1 + w]
            out |= occupied & dense & unknown
    return out


def _ray_free(grid: Grid, origins: np.ndarray, ends: np.ndarray, z_max: float) -> np.ndarray:
    """[rows, cols] bool: cells crossed by the rays below ``z_max``, short of the end cell."""
    free = np.zeros(grid.shape, dtype=bool)
    step = grid.resolution / 2
    for s in range(0, len(origins), 20000):
        o, e = origins[s : s + 20000], ends[s : s + 20000]
        d = e - o
        length = np.linalg.norm(d, axis=1)
        n = int(np.ceil(length.max() / step)) if len(length) else 0
        if n == 0:
            continue
        t = np.arange(n) * step  # [S] metres along the ray
        ok = t[None, :] < (length[:, None] - grid.resolution)
        p = o[:, None, :] + (d / np.maximum(length, 1e-9)[:, None])[:, None, :] * t[None, :, None]
        ok &= p[..., 2] <= z_max
        p = p[ok]
        r, c, inside = grid.cells(p[:, :2])
        free[r[inside], c[inside]] = True
    return free


def build_floorplan(run: Run, options: FloorplanOptions, device: str = "cpu") -> Floorplan:
    """The occupancy and semantic grids of a loaded run (see the module docstring)."""
    options.check()
    if len(run.map) == 0:
        raise RunFolderError(f"{run.path}: the map has no Gaussians; re-run `sgtool slam`")
    g_pts, g_lab = gaussian_points(run, options.min_opacity)
    surf = render_surface(run, options, device)
    if options.occupied_from == "views":
        pts, lab = surf.points, surf.labels
    else:
        pts, lab = g_pts, g_lab
    if len(pts) == 0:
        raise RunFolderError(f"{run.path}: the map renders empty at every frame; nothing to map")
    floor_z, floor_from, rot = level_floor(pts, lab, run)
    if rot is not None:  # draw the plan in the floor's frame: its normal is z there
        pts, g_pts = pts @ rot.T, g_pts @ rot.T
        surf.ray_origins, surf.ray_ends = surf.ray_origins @ rot.T, surf.ray_ends @ rot.T
    lo, hi = floor_z + options.band[0], floor_z + options.band[1]
    gz = g_pts[:, 2]
    if not ((gz >= lo) & (gz <= hi)).any():
        raise RunFolderError(
            f"{run.path}: no Gaussians between {options.band[0]:g} and {options.band[1]:g} m "
            f"above the floor (z = {floor_z:.3f} m; the map spans z {gz.min():.2f} to "
            f"{gz.max():.2f} m); pass a --height-band inside that range"
        )
    names = [n.lower() for n in (run.class_names or [])]
    floor_id = names.index("floor") if "floor" in names and run.classifier is not None else -1
    # points labelled floor never block (they are blends at the floor's edges); without a
    # floor label (-1 is also "no label") every point counts
    not_floor = lab != floor_id if floor_id >= 0 else np.ones(len(lab), dtype=bool)
    blocking = (pts[:, 2] >= lo) & (pts[:, 2] <= hi) & not_floor
    phase = border_phase(pts[blocking, :2], options.resolution) if blocking.any() else None
    all_xy = np.concatenate([pts[:, :2], g_pts[:, :2]])
    grid = Grid.around(all_xy, options.resolution, phase=phase)
    rows, cols, inside = grid.cells(pts[:, :2])
    in_band = inside & (pts[:, 2] >= lo) & (pts[:, 2] <= hi) & not_floor
    below = inside & (pts[:, 2] < lo)
    hits = np.zeros(grid.shape, dtype=np.int64)
    np.add.at(hits, (rows[in_band], cols[in_band]), 1)
    occupied = hits >= options.min_hits
    free = _ray_free(grid, surf.ray_origins, surf.ray_ends, hi)
    seen_floor = np.zeros(grid.shape, dtype=bool)
    seen_floor[rows[below], cols[below]] = True
    free = (free | seen_floor) & ~occupied
    if options.spill_ratio > 0:
        occupied &= ~_spill(hits, occupied, free, options.spill_ratio)
    codes = np.full(grid.shape, CODE_UNKNOWN, dtype=np.int8)
    codes[free] = CODE_FREE
    codes[occupied] = CODE_OCCUPIED
    sem_occ = _majority(rows[in_band], cols[in_band], lab[in_band], grid.shape)
    sem_free = _majority(rows[below], cols[below], lab[below], grid.shape)
    semantic = np.full(grid.shape, -1, dtype=np.int64)
    semantic[free] = np.where(sem_free[free] >= 0, sem_free[free], floor_id)
    semantic[occupied] = sem_occ[occupied]
    return Floorplan(
        grid=grid,
        codes=codes,
        semantic=semantic,
        floor_z=floor_z,
        band=options.band,
        class_names=run.class_names,
        class_colors=run.class_colors,
        counts={
            "occupied": int(occupied.sum()),
            "free": int(free.sum()),
            "unknown": int((codes == CODE_UNKNOWN).sum()),
            "views": int(len(view_indices(len(run.c2w), options.max_views))),
        },
        floor_from=floor_from,
        world_to_plan=rot,
    )
