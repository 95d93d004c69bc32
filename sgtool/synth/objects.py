"""Ground-truth object instances of the synthetic room, for ``OUT/objects.json``.

An instance is a maximal set of same-class mesh pieces (the primitives' faces, which share no
vertices with each other) whose bounding boxes touch: the bed's frame, mattress and headboard
are one bed, each of the five pictures is its own. Walls, floor and ceiling are structure.
Boxes are those of the instance's triangles and the centroid is the AABB's centre (as for a
run's instances: a surface mean depends on which faces a run saw), in the same schema and
with the same box functions as ``sgtool objects``.
"""

from __future__ import annotations

import numpy as np

from sgtool.objects.boxes import aabb_of, obb_of
from sgtool.objects.instances import STRUCTURE_CLASSES
from sgtool.objects.schema import ObjectInstance, objects_document
from sgtool.synth.scene import CLASSES, Room

#: pieces whose boxes are closer than this (metres) belong to the same instance
TOUCH_M = 1e-3


def _triangle_pieces(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """[T] id of the vertex-connected piece each triangle belongs to."""
    lab = np.arange(n_vertices)
    a = np.concatenate([triangles[:, 0], triangles[:, 1]])
    b = np.concatenate([triangles[:, 1], triangles[:, 2]])
    while True:
        m = np.minimum(lab[a], lab[b])
        new = lab.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]
        if np.array_equal(new, lab):
            break
        lab = new
    return lab[triangles[:, 0]]


def instance_of_triangles(room: Room) -> np.ndarray:
    """[T] instance index of every triangle of ``room`` (-1 for structure), 0.. in the order
    of :func:`room_objects`."""
    tris = room.triangles
    piece = _triangle_pieces(tris, len(room.vertices))
    out = np.full(len(tris), -1, dtype=np.int64)
    structure = {i for i, (n, _) in enumerate(CLASSES) if n in STRUCTURE_CLASSES}
    k = 0
    for c in range(len(CLASSES)):
        if c in structure:
            continue
        ids = np.unique(piece[room.tri_labels == c])
        if len(ids) == 0:
            continue
        lo = np.array([room.vertices[tris[piece == p].ravel()].min(0) for p in ids])
        hi = np.array([room.vertices[tris[piece == p].ravel()].max(0) for p in ids])
        touch = np.all(
            (lo[:, None] <= hi[None] + TOUCH_M) & (lo[None] <= hi[:, None] + TOUCH_M), axis=-1
        )
        group = np.arange(len(ids))
        while True:  # connected components of the touch graph
            new = np.where(touch, group[None, :], len(ids)).min(1)
            if np.array_equal(new, group):
                break
            group = new
        for g in np.unique(group):
            for p in ids[group == g]:
                out[piece == p] = k
            k += 1
    return out


def room_objects(room: Room) -> list[ObjectInstance]:
    """The room's object instances, ids 0.. by class id (then by position in the layout)."""
    inst = instance_of_triangles(room)
    v = room.vertices[room.triangles]  # [T, 3, 3]
    out = []
    for k in range(int(inst.max()) + 1):
        m = inst == k
        pts = v[m].reshape(-1, 3)
        c = int(room.tri_labels[m][0])
        aabb = aabb_of(pts)
        out.append(
            ObjectInstance(
                id=k,
                class_id=c,
                class_name=CLASSES[c][0],
                centroid=aabb.centre,
                aabb=aabb,
                obb=obb_of(pts),
            )
        )
    return out


def objects_json(room: Room) -> dict:
    """The ``objects.json`` document of ``room`` (ground truth)."""
    return objects_document(
        room_objects(room),
        source="synth",
        class_names=[n for n, _ in CLASSES],
        structure_classes=list(STRUCTURE_CLASSES),
        params={"instance": "same-class mesh pieces whose boxes touch"},
    )
