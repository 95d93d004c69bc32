"""Test helper: a 3 x 3 x 2 m room with two chairs and a table, as a run folder (no SLAM).

The room is built with the synthetic room's ``MeshBuilder`` (4 cm grid): its vertices are
the Gaussian centres (radius 2 cm, opacity 0.95, one-hot embeddings), its triangles the
ground-truth mesh. Four cameras at the room centre look at the four walls.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sgtool.export.meshio import MeshData
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.objects.boxes import aabb_of, obb_of
from sgtool.objects.schema import ObjectInstance, objects_document
from sgtool.synth.geometry import MeshBuilder

from ..export.make_run import classifier_for, look_at, write_run

CLASS_NAMES = ["floor", "wall", "ceiling", "chair", "table"]
CLASS_COLORS = [(152, 223, 138), (174, 199, 232), (200, 200, 200), (214, 39, 40), (255, 152, 150)]
ROOM = np.array([3.0, 3.0, 2.0])
#: (class, lo, hi) of the objects
OBJECTS = [
    (3, (0.5, 0.5, 0.0), (0.9, 0.9, 0.8)),
    (3, (2.0, 0.6, 0.0), (2.4, 1.0, 0.8)),
    (4, (1.0, 1.8, 0.0), (2.0, 2.4, 0.75)),
]


@dataclass
class Room:
    run_dir: Path
    mesh: MeshData
    gt: list[ObjectInstance]
    c2w: np.ndarray


def build_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    b = MeshBuilder(cell_m=0.04)
    z0, hi = np.zeros(3), ROOM
    b.face(2, 1, 0.0, z0, hi, 0)
    b.face(0, 1, 0.0, z0, hi, 1)
    b.face(0, -1, ROOM[0], z0, hi, 1)
    b.face(1, 1, 0.0, z0, hi, 1)
    b.face(1, -1, ROOM[1], z0, hi, 1)
    for c, lo, top in OBJECTS:
        b.box(lo, top, c, skip=("z-",))
    return b.build()


def gt_objects(verts: np.ndarray, tris: np.ndarray, tri_labels: np.ndarray) -> list[ObjectInstance]:
    out = []
    v = verts[tris]
    centre = v.mean(1)
    for k, (c, lo, hi) in enumerate(OBJECTS):
        m = (tri_labels == c) & np.all(
            (centre >= np.asarray(lo) - 1e-6) & (centre <= np.asarray(hi) + 1e-6), 1
        )
        pts = v[m].reshape(-1, 3)
        box = aabb_of(pts)  # the centroid is the box centre, as in sgtool.synth.objects
        out.append(ObjectInstance(k, c, CLASS_NAMES[c], box.centre, box, obb_of(pts)))
    return out


def room_run(
    run_dir: Path,
    *,
    semantic: bool = True,
    with_gt: Path | None = None,
    world: np.ndarray | None = None,
) -> Room:
    """Write the room as a run folder; with ``with_gt`` also SCENE/objects.json + mesh.ply.
    ``world`` [4, 4]: a rigid transform applied to the room and the cameras (a world frame
    that is not z-up, as SUN3D's first-camera frame)."""
    verts, _normals, tris, tri_labels = build_mesh()
    gt = gt_objects(verts, tris, tri_labels)  # boxes in the room's own z-up frame
    if world is not None:
        verts = verts @ world[:3, :3].T + world[:3, 3]
    vlab = np.empty(len(verts), dtype=np.int64)
    vlab[tris.ravel()] = np.repeat(tri_labels, 3)
    nf = 16
    emb = np.zeros((len(verts), nf), dtype=np.float32)
    emb[np.arange(len(verts)), vlab] = 1.0
    rgb = np.asarray(CLASS_COLORS, dtype=np.float32)[vlab] / 255
    gmap = GaussianMap.from_points(
        torch.tensor(verts, dtype=torch.float32),
        torch.full((len(verts),), 0.02),
        torch.tensor(rgb),
        torch.tensor(emb),
        opacity=0.95,
    )
    eye = (1.5, 1.5, 1.4)
    c2w = np.stack(
        [look_at(eye, (1.5 + dx, 1.5 + dy, 0.3)) for dx, dy in ((1, 0), (0, 1), (-1, 0), (0, -1))]
    )
    if world is not None:
        c2w = world[None] @ c2w
    camera = Camera(128, 96, 64.0, 64.0, 63.5, 47.5)
    write_run(
        run_dir,
        gmap,
        c2w,
        camera,
        classifier=classifier_for(nf, len(CLASS_NAMES)) if semantic else None,
        class_names=list(CLASS_NAMES) if semantic else None,
        class_colors=list(CLASS_COLORS) if semantic else None,
        gt_c2w=c2w,
    )
    mesh = MeshData(verts, tris, None, vlab, list(CLASS_NAMES))
    if with_gt is not None:
        from sgtool.export.meshio import write_mesh_ply

        with_gt.mkdir(parents=True, exist_ok=True)
        write_mesh_ply(with_gt / "mesh.ply", mesh)
        doc = objects_document(
            gt, source="synth", class_names=CLASS_NAMES, structure_classes=[], params={}
        )
        (with_gt / "objects.json").write_text(json.dumps(doc))
    return Room(Path(run_dir), mesh, gt, c2w)
