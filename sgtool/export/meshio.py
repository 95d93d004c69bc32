"""Triangle meshes as plain arrays, and their PLY read/write (vertex colour and label).

Written layout (binary little-endian): ``vertex`` with ``x y z`` float, ``red green blue``
uchar, and for labelled meshes ``quality`` float (= label, MeshLab's per-vertex scalar) and
``label`` int (-1 = unlabelled); ``face`` with ``list uchar int vertex_indices``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgtool.errors import DataError
from sgtool.export.common import (
    CLASSES_JSON,
    class_names_from_comments,
    classes_comment,
    read_classes_json,
    write_ply_atomic,
)


@dataclass
class MeshData:
    """A triangle mesh. V vertices, M triangles.

    Attributes:
        vertices: [V, 3] float64 metres.
        faces: [M, 3] int64 vertex indices.
        colors: [V, 3] uint8, or None.
        labels: [V] int64 class ids (-1 = unlabelled), or None.
        class_names: names of the label ids, or None.
        quality: [V] float32 per-vertex scalar to write as ``quality`` (overrides labels'), or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    labels: np.ndarray | None = None
    class_names: list[str] | None = None
    quality: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def translated(self, offset: np.ndarray) -> MeshData:
        """A copy moved by ``offset`` [3] metres."""
        return MeshData(
            self.vertices + np.asarray(offset, dtype=np.float64).reshape(1, 3),
            self.faces.copy(),
            None if self.colors is None else self.colors.copy(),
            None if self.labels is None else self.labels.copy(),
            self.class_names,
            None if self.quality is None else self.quality.copy(),
        )

    def transformed(self, T: np.ndarray) -> MeshData:  # noqa: N803
        """A copy with vertices mapped by the 4x4 rigid transform ``T``."""
        T = np.asarray(T, dtype=np.float64)  # noqa: N806
        out = self.translated(np.zeros(3))
        out.vertices = self.vertices @ T[:3, :3].T + T[:3, 3]
        return out

    def area(self) -> float:
        """Total surface area in square metres."""
        return float(triangle_areas(self.vertices, self.faces).sum())


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[M] areas (m^2) of the triangles ``faces`` [M, 3] over ``vertices`` [V, 3]."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def write_mesh_ply(path: str | Path, mesh: MeshData) -> Path:
    """Write ``mesh`` as binary PLY (atomic). Labels add ``quality`` + ``label``."""
    from plyfile import PlyElement

    path = Path(path)
    n = mesh.num_vertices
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if mesh.quality is not None or mesh.labels is not None:
        fields += [("quality", "<f4")]
    if mesh.labels is not None:
        fields += [("label", "<i4")]
    v = np.zeros(n, dtype=np.dtype(fields))
    for i, k in enumerate("xyz"):
        v[k] = mesh.vertices[:, i]
    if mesh.colors is not None:
        for i, k in enumerate(("red", "green", "blue")):
            v[k] = mesh.colors[:, i]
    if mesh.labels is not None:
        v["label"] = mesh.labels
        v["quality"] = mesh.labels
    if mesh.quality is not None:
        v["quality"] = mesh.quality
    f = np.zeros(mesh.num_faces, dtype=[("vertex_indices", "<i4", (3,))])
    f["vertex_indices"] = mesh.faces
    elements = [PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]
    write_ply_atomic(path, elements, classes_comment(mesh.class_names))
    return path


#: the mesh files read_mesh takes: PLY via plyfile, the rest via Open3D
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")


def read_mesh(path: str | Path, *, what: str = "mesh") -> MeshData:
    """Read a triangle mesh (PLY via plyfile; OBJ/OFF/STL/GLB via Open3D).

    Labels come from an integer vertex property ``label`` (PLY only); class names from an
    ``sgtool classes`` comment or a classes.json beside the file.

    Raises:
        DataError: missing file, not a mesh, or a mesh without triangles.
    """
    path = Path(path)
    if path.is_dir():
        plys = sorted(p.name for p in path.glob("*.ply"))
        hint = f", e.g. {path / plys[0]}" if plys else ""
        raise DataError(f"{path} is a folder; give the {what} file itself (.ply){hint}")
    if not path.is_file():
        raise DataError(f"{path}: no such {what} file; give the path of a triangle mesh (.ply)")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise DataError(
            f"{path}: not a mesh file ({suffix or 'no suffix'}); give a triangle mesh "
            f"({', '.join(MESH_SUFFIXES)})"
        )
    mesh = _read_ply(path, what) if suffix == ".ply" else _read_o3d(path, what)
    if mesh.num_faces == 0 or mesh.num_vertices == 0:
        raise DataError(f"{path}: the {what} has no triangles; give a triangle mesh, not points")
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.num_vertices:
        raise DataError(f"{path}: face indices outside the {mesh.num_vertices} vertices")
    if not np.isfinite(mesh.vertices).all():
        raise DataError(f"{path}: the {what} has non-finite vertex coordinates")
    if mesh.class_names is None and mesh.labels is not None:
        mesh.class_names = read_classes_json(path.parent / CLASSES_JSON)
    return mesh


def _read_ply(path: Path, what: str) -> MeshData:
    from plyfile import PlyData, PlyParseError

    try:
        try:
            ply = PlyData.read(
                str(path), known_list_len={"face": {"vertex_indices": 3, "vertex_index": 3}}
            )
            faces = _faces(ply)
        except (PlyParseError, ValueError, TypeError):  # not all triangles: slow generic path
            ply = PlyData.read(str(path))
            faces = _faces(ply)
        vert = ply["vertex"].data
        vertices = np.stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"], 1)
    except (PlyParseError, KeyError, ValueError, OSError, IndexError) as exc:
        raise DataError(f"{path}: not a PLY {what} ({exc}); give a triangle mesh") from exc
    names = set(vert.dtype.names or ())
    colors = None
    if {"red", "green", "blue"} <= names:
        colors = np.stack([np.asarray(vert[k]) for k in ("red", "green", "blue")], 1)
        if colors.dtype.kind == "f":
            colors = np.clip(np.rint(colors * 255.0), 0, 255)
        colors = colors.astype(np.uint8)
    labels = None
    if "label" in names:
        labels = np.asarray(vert["label"]).astype(np.int64)
    return MeshData(vertices, faces, colors, labels, class_names_from_comments(ply.comments))


def _faces(ply) -> np.ndarray:
    if "face" not in ply:
        return np.zeros((0, 3), dtype=np.int64)
    data = ply["face"].data
    key = next((k for k in ("vertex_indices", "vertex_index") if k in data.dtype.names), None)
    if key is None:
        raise KeyError("face element has no vertex_indices")
    col = data[key]
    if col.dtype != object:
        return np.asarray(col, dtype=np.int64).reshape(-1, 3)
    tris = []  # triangulate polygons as fans
    for poly in col:
        poly = np.asarray(poly, dtype=np.int64)
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_o3d(path: Path, what: str) -> MeshData:
    import open3d as o3d

    try:  # Open3D's own "[Open3D WARNING] Read ... failed" would leak past the one-line error
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            m = o3d.io.read_triangle_mesh(str(path))
    except Exception as exc:  # noqa: BLE001 - open3d raises plain RuntimeErrors
        raise DataError(f"{path}: not a {what} Open3D can read ({exc})") from exc
    if not m.has_vertices():
        raise DataError(f"{path}: Open3D reads no {what} from it; give a triangle mesh (.ply)")
    colors = None
    if m.has_vertex_colors():
        colors = np.clip(np.rint(np.asarray(m.vertex_colors) * 255), 0, 255).astype(np.uint8)
    return MeshData(
        np.asarray(m.vertices, dtype=np.float64),
        np.asarray(m.triangles, dtype=np.int64).reshape(-1, 3),
        colors,
    )


def to_open3d_tensor(mesh: MeshData):
    """An ``open3d.t.geometry.TriangleMesh`` (float32 positions, int32 indices)."""
    import open3d as o3d
    import open3d.core as o3c

    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3c.Tensor(mesh.vertices.astype(np.float32))
    m.triangle.indices = o3c.Tensor(mesh.faces.astype(np.int32))
    return m
