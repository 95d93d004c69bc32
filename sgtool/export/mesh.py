"""Meshes from a Gaussian map: TSDF fusion of rendered depth/colour, and a semantic mesh.

Fusion uses Open3D's tensor ``VoxelBlockGrid`` (TSDF with ``tsdf``/``weight``/``color``
voxels); the legacy ``ScalableTSDFVolume`` of open3d 0.20 returns empty meshes.

Steps of :func:`mesh_from_map`:

1. Render the map at every view pose (the run's keyframes): colour C, depth D, silhouette S.
2. Keep pixels with S > ``silhouette_min`` (0.5) and use the *normalised* depth D / S and
   colour C / S there (the renderer composites onto a zero background, so D and C are
   weighted by S; dividing gives the expected surface depth / colour of the covered part).
   Other pixels get depth 0 (invalid; Open3D skips them).
3. Integrate each view into the TSDF (float depth in metres, ``depth_scale`` 1, extrinsic =
   w2c), then extract the zero-crossing with marching cubes.

:func:`label_vertices` gives every mesh vertex the label of the Gaussian with the largest
density ``opacity * exp(-|x - mu|^2 / (2 r^2))`` at the vertex among its ``k`` nearest
Gaussian centres, and the semantic mesh colours each vertex by its class colour.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import torch

from sgtool.errors import DataError
from sgtool.export.common import label_colors
from sgtool.export.meshio import MeshData
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render.renderer import Renderer

log = logging.getLogger(__name__)

#: default TSDF voxel edge, metres
DEFAULT_VOXEL_SIZE = 0.02
#: default truncation distance = this many voxels
DEFAULT_TRUNC_VOXELS = 4.0
#: rendered pixels with silhouette above this carry depth into the fusion
DEFAULT_SILHOUETTE_MIN = 0.5
#: added to cx, cy for Open3D, whose integration picks pixel int(u) (see TSDFFusion)
O3D_PIXEL_OFFSET = 0.5


@dataclass
class TSDFOptions:
    """Parameters of the TSDF fusion (metres)."""

    voxel_size: float = DEFAULT_VOXEL_SIZE  # voxel edge
    trunc: float | None = None  # truncation distance; None = 4 voxels
    depth_max: float | None = None  # depths beyond this are ignored; None = no limit
    weight_threshold: float = 0.5  # keep voxels with weight (= views fused) above this
    block_resolution: int = 8  # voxels per block edge (Open3D hash-map granularity)

    def resolved_trunc(self) -> float:
        return self.trunc if self.trunc is not None else DEFAULT_TRUNC_VOXELS * self.voxel_size

    def check(self) -> None:
        from sgtool.errors import ConfigError

        if not self.voxel_size > 0:
            raise ConfigError(f"--voxel-size must be > 0 metres, got {self.voxel_size}")
        if not self.resolved_trunc() >= self.voxel_size:
            raise ConfigError(
                f"--trunc ({self.resolved_trunc()} m) must be at least the voxel size "
                f"({self.voxel_size} m)"
            )


class TSDFFusion:
    """Incremental TSDF fusion of RGB-D views into an Open3D ``VoxelBlockGrid``."""

    def __init__(self, camera: Camera, options: TSDFOptions | None = None, *, blocks: int = 4096):
        import open3d as o3d
        import open3d.core as o3c

        self.options = options or TSDFOptions()
        self.options.check()
        self.camera = camera
        self._o3d, self._o3c = o3d, o3c
        # the hash map grows on demand; `blocks` is only the initial capacity
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight", "color"),
            (o3c.float32, o3c.float32, o3c.float32),
            ((1), (1), (3)),
            self.options.voxel_size,
            self.options.block_resolution,
            blocks,
        )
        # Open3D behaves as if pixel u covered [u, u+1) (it truncates the projected voxel
        # coordinate); sgtool's pixel u covers [u-0.5, u+0.5], so shift the principal point by
        # +0.5 (measured on exact depth of slanted planes: 1 mm mean error instead of 5 mm)
        K = camera.K.copy()  # noqa: N806
        K[0, 2] += O3D_PIXEL_OFFSET
        K[1, 2] += O3D_PIXEL_OFFSET
        self._intrinsic = o3c.Tensor(K, o3c.float64)
        self.num_views = 0

    def integrate(
        self,
        depth_m: np.ndarray,  # [H, W] float32 metres, 0 = invalid
        rgb: np.ndarray,  # [H, W, 3] float32 in [0, 1]
        w2c: np.ndarray,  # [4, 4] world-to-camera
    ) -> None:
        """Fuse one view (image size must match the camera)."""
        o3d, o3c = self._o3d, self._o3c
        h, w = self.camera.height, self.camera.width
        if depth_m.shape != (h, w) or rgb.shape != (h, w, 3):
            raise ValueError(f"view is {depth_m.shape}/{rgb.shape}, camera is {h}x{w}")
        if not (depth_m > 0).any():
            return
        opt = self.options
        depth_max = opt.depth_max if opt.depth_max is not None else float(depth_m.max()) + 1.0
        mult = opt.resolved_trunc() / opt.voxel_size
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_m, np.float32)))
        color = o3d.t.geometry.Image(
            o3c.Tensor(np.ascontiguousarray(np.clip(rgb, 0.0, 1.0), np.float32))
        )
        ext = o3c.Tensor(np.asarray(w2c, dtype=np.float64), o3c.float64)
        blocks = self.grid.compute_unique_block_coordinates(
            depth, self._intrinsic, ext, 1.0, depth_max, mult
        )
        self.grid.integrate(
            blocks, depth, color, self._intrinsic, self._intrinsic, ext, 1.0, depth_max, mult
        )
        self.num_views += 1

    def extract(self) -> MeshData:
        """The fused surface as a vertex-coloured :class:`MeshData` (may be empty)."""
        if self.num_views == 0:
            return MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        m = self.grid.extract_triangle_mesh(self.options.weight_threshold)
        if "positions" not in m.vertex or m.vertex.positions.shape[0] == 0:
            return MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        verts = m.vertex.positions.numpy().astype(np.float64)
        faces = m.triangle.indices.numpy().astype(np.int64)
        colors = None
        if "colors" in m.vertex:
            c = m.vertex.colors.numpy()
            colors = np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
        return MeshData(verts, faces, colors)


def fuse_views(
    views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    camera: Camera,
    options: TSDFOptions | None = None,
) -> MeshData:
    """TSDF-fuse ``(depth_m [H, W], rgb [H, W, 3], w2c [4, 4])`` views into a mesh."""
    fusion = TSDFFusion(camera, options)
    for depth, rgb, w2c in views:
        fusion.integrate(depth, rgb, w2c)
    return fusion.extract()


@torch.no_grad()
def render_view(
    gmap: GaussianMap,
    camera: Camera,
    w2c: np.ndarray,  # [4, 4]
    *,
    renderer: Renderer | None = None,
    silhouette_min: float = DEFAULT_SILHOUETTE_MIN,
) -> tuple[np.ndarray, np.ndarray]:
    """Render normalised depth [H, W] (0 where silhouette <= min) and colour [H, W, 3].

    ``renderer``: default ``Renderer.resolve("auto", gmap.device)``."""
    renderer = renderer or Renderer.resolve("auto", gmap.device)
    means = gmap.means
    w2c_t = torch.as_tensor(np.asarray(w2c), dtype=means.dtype, device=means.device)
    out = renderer.render_map(gmap, camera, w2c_t, features=False)
    sil = out.silhouette
    keep = sil > silhouette_min
    s = torch.where(keep, sil, torch.ones_like(sil))
    depth = torch.where(keep, out.depth / s, torch.zeros_like(sil))
    color = (out.rgb / s[..., None]).clamp(0.0, 1.0)
    return depth.float().cpu().numpy(), color.float().cpu().numpy()


def mesh_from_map(
    gmap: GaussianMap,
    camera: Camera,
    c2w: np.ndarray,  # [K, 4, 4] view poses
    options: TSDFOptions | None = None,
    *,
    renderer: Renderer | None = None,
    silhouette_min: float = DEFAULT_SILHOUETTE_MIN,
    progress: Callable[[int, int], None] | None = None,
) -> MeshData:
    """Render the map at the ``c2w`` poses and TSDF-fuse the views (see module docstring).

    ``renderer``: default ``Renderer.resolve("auto", gmap.device)``.

    Raises:
        DataError: the map is empty or the fusion produced no triangles.
    """
    if len(gmap) == 0:
        raise DataError("the map has no Gaussians, so there is no surface to mesh")
    renderer = renderer or Renderer.resolve("auto", gmap.device)
    fusion = TSDFFusion(camera, options)
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    for i, pose in enumerate(c2w):
        w2c = np.linalg.inv(pose)
        depth, color = render_view(
            gmap, camera, w2c, renderer=renderer, silhouette_min=silhouette_min
        )
        fusion.integrate(depth, color, w2c)
        if progress is not None:
            progress(i + 1, len(c2w))
    mesh = fusion.extract()
    if mesh.num_faces == 0:
        raise DataError(
            f"TSDF fusion of {len(c2w)} rendered views gave an empty mesh (no pixel with "
            f"silhouette > {silhouette_min}, or --voxel-size too large)"
        )
    return mesh


def label_vertices(
    vertices: np.ndarray,  # [V, 3] metres
    gmap: GaussianMap,
    labels: np.ndarray,  # [N] int class id per Gaussian
    *,
    k: int = 8,
    chunk: int = 200_000,
) -> np.ndarray:
    """[V] int64 label of the Gaussian with the largest density at each vertex (k nearest)."""
    import open3d.core as o3c

    n = len(gmap)
    if n == 0:
        return np.full(len(vertices), -1, dtype=np.int64)
    means = gmap.means.detach().float().cpu().numpy()
    radii = gmap.radii.detach().double().cpu().numpy()
    opacity = gmap.opacity.detach().double().cpu().numpy()
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    k = min(k, n)
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(np.ascontiguousarray(means)))
    nns.knn_index()
    out = np.empty(len(vertices), dtype=np.int64)
    q_all = np.ascontiguousarray(vertices, dtype=np.float32)
    for s in range(0, len(vertices), chunk):
        q = q_all[s : s + chunk]
        idx, d2 = nns.knn_search(o3c.Tensor(q), k)
        idx = idx.numpy().astype(np.int64).reshape(len(q), k)
        d2 = d2.numpy().astype(np.float64).reshape(len(q), k)
        # log density, to avoid underflow for far vertices
        score = np.log(opacity[idx] + 1e-12) - d2 / (2.0 * radii[idx] ** 2)
        best = idx[np.arange(len(q)), score.argmax(1)]
        out[s : s + chunk] = labels[best]
    return out


def semantic_mesh(
    mesh: MeshData,
    gmap: GaussianMap,
    labels: np.ndarray,  # [N] per Gaussian
    class_names: list[str] | None,
    class_colors: list[tuple[int, int, int]] | None,
) -> MeshData:
    """Copy of ``mesh`` with per-vertex labels (:func:`label_vertices`) and class colours."""
    vlabels = label_vertices(mesh.vertices, gmap, labels)
    num = len(class_names) if class_names else int(np.max(labels, initial=-1)) + 1
    return MeshData(
        mesh.vertices,
        mesh.faces,
        label_colors(vlabels, num, class_colors),
        vlabels,
        class_names,
    )
