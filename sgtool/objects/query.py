"""``sgtool query``: the instances of one class, nearest first.

Distance is from the query point to the instance's centroid (metres). The default query point
is the run's last camera position (where the robot is at the end of the run).
"""

from __future__ import annotations

import difflib

import numpy as np

from sgtool.errors import ConfigError
from sgtool.objects.schema import ObjectInstance


def resolve_class(name: str, class_names: list[str], structure: list[str]) -> int:
    """Class id of ``name`` (case-insensitive); an unknown name is a ConfigError that lists
    the known object classes and the closest matches."""
    low = [n.lower() for n in class_names]
    if name.lower() in low:
        return low.index(name.lower())
    objects = [n for n in class_names if n.lower() not in {s.lower() for s in structure}]
    close = difflib.get_close_matches(name.lower(), low, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(class_names[low.index(c)] for c in close)}? " if close else ""
    raise ConfigError(
        f"unknown class {name!r}; {hint}known classes: {', '.join(objects) or '(none)'}"
    )


def query(
    objects: list[ObjectInstance],
    class_id: int,
    near: np.ndarray,  # [3] metres
    radius: float | None = None,
) -> list[tuple[ObjectInstance, float]]:
    """``(instance, distance_m)`` of class ``class_id`` within ``radius``, nearest first."""
    near = np.asarray(near, dtype=np.float64).reshape(3)
    hits = [
        (o, float(np.linalg.norm(o.centroid - near))) for o in objects if o.class_id == class_id
    ]
    if radius is not None:
        hits = [h for h in hits if h[1] <= radius]
    return sorted(hits, key=lambda h: (h[1], h[0].id))
