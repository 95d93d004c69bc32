"""The ``objects.json`` schema, shared by ``sgtool objects`` (a run's instances) and
``sgtool synth`` (the ground-truth objects of its room). docs/objects.md describes it.

    {
      "format": "sgtool objects", "version": 1,
      "source": "run" | "synth",
      "class_names": [...], "structure_classes": ["wall", "floor", "ceiling"],
      "params": {...},                      # how the instances were made
      "objects": [
        {"id": 0, "class": 6, "class_name": "chair",
         "centroid": [x, y, z],                              # metres, world frame (z up)
         "aabb": {"min": [x, y, z], "max": [x, y, z]},
         "obb": {"centre": [x, y, z], "extent": [dx, dy, dz],  # full side lengths
                 "rotation": [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]]},
         "num_gaussians": 1234,             # 0 for ground truth
         "confidence": 0.97}                # mean classifier softmax; 1.0 for ground truth
      ]
    }
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sgtool.errors import DataError
from sgtool.objects.boxes import Box, OrientedBox

FORMAT = "sgtool objects"
VERSION = 1
OBJECTS_JSON = "objects.json"


@dataclass
class ObjectInstance:
    """One object instance: its class, boxes and (for a run) its Gaussians."""

    id: int
    class_id: int
    class_name: str
    centroid: np.ndarray  # [3] metres
    aabb: Box
    obb: OrientedBox
    num_gaussians: int = 0
    confidence: float = 1.0
    members: np.ndarray | None = field(default=None, repr=False)  # [M] Gaussian indices

    def to_json(self) -> dict[str, Any]:
        r = lambda a: [round(float(x), 6) for x in np.asarray(a).ravel()]  # noqa: E731
        return {
            "id": int(self.id),
            "class": int(self.class_id),
            "class_name": self.class_name,
            "centroid": r(self.centroid),
            "aabb": {"min": r(self.aabb.min), "max": r(self.aabb.max)},
            "obb": {
                "centre": r(self.obb.centre),
                "extent": r(self.obb.extent),
                "rotation": [r(row) for row in np.asarray(self.obb.rotation)],
            },
            "num_gaussians": int(self.num_gaussians),
            "confidence": round(float(self.confidence), 6),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ObjectInstance:
        """Parse one entry (KeyError / TypeError / ValueError on a malformed one)."""

        def vec(v: Any, n: int = 3) -> np.ndarray:
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (n,) or not np.isfinite(a).all():
                raise ValueError(f"expected {n} finite numbers, got {v!r}")
            return a

        rot = np.asarray(d["obb"]["rotation"], dtype=np.float64)
        if rot.shape != (3, 3):
            raise ValueError("obb.rotation must be 3x3")
        return cls(
            id=int(d["id"]),
            class_id=int(d["class"]),
            class_name=str(d["class_name"]),
            centroid=vec(d["centroid"]),
            aabb=Box(vec(d["aabb"]["min"]), vec(d["aabb"]["max"])),
            obb=OrientedBox(vec(d["obb"]["centre"]), vec(d["obb"]["extent"]), rot),
            num_gaussians=int(d.get("num_gaussians", 0)),
            confidence=float(d.get("confidence", 1.0)),
        )


def objects_document(
    objects: list[ObjectInstance],
    *,
    source: str,
    class_names: list[str],
    structure_classes: list[str],
    params: dict[str, Any],
) -> dict[str, Any]:
    """The whole objects.json document (see the module docstring)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "source": source,
        "class_names": list(class_names),
        "structure_classes": list(structure_classes),
        "params": params,
        "objects": [o.to_json() for o in objects],
    }


def read_objects_json(path: str | Path) -> tuple[list[ObjectInstance], dict[str, Any]]:
    """Read an objects.json -> (instances, the document without ``objects``).

    Raises:
        DataError: missing, not JSON, or not in the schema above.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"{path}: no such objects file; run `sgtool objects RUN` "
            "(or `sgtool synth` for ground truth) first"
        )
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a JSON file ({exc}); regenerate it") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("objects"), list):
        raise DataError(f"{path}: not an sgtool objects.json (no 'objects' list); regenerate it")
    out = []
    for i, entry in enumerate(doc["objects"]):
        try:
            out.append(ObjectInstance.from_json(entry))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path}: object {i} is malformed ({exc}); regenerate it") from exc
    meta = {k: v for k, v in doc.items() if k != "objects"}
    return out, meta
