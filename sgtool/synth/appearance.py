"""``sgtool synth --appearance varied``: object colours that do not give the class away.

By default every class has its own albedo (a chair is always dark grey), so a segmenter can
learn colour -> class. With ``varied`` each object instance (as in ``objects.json``) and each
piece of structure (a wall, the floor, the ceiling) draws its base albedo from one palette
shared by all classes; the per-class texture pattern still modulates it.
"""

from __future__ import annotations

import numpy as np

from sgtool.synth.objects import _triangle_pieces, instance_of_triangles
from sgtool.synth.scene import Room

#: the shared palette (linear-ish RGB in [0, 1]): the class albedos of the default room plus
#: a few neutral and saturated surfaces
PALETTE = np.array(
    [
        (0.55, 0.42, 0.30), (0.80, 0.78, 0.70), (0.35, 0.45, 0.70), (0.55, 0.25, 0.22),
        (0.60, 0.45, 0.28), (0.30, 0.30, 0.32), (0.70, 0.62, 0.45), (0.45, 0.55, 0.50),
        (0.90, 0.85, 0.55), (0.50, 0.35, 0.60), (0.65, 0.25, 0.35), (0.25, 0.50, 0.30),
        (0.85, 0.85, 0.85), (0.20, 0.25, 0.45), (0.75, 0.55, 0.50), (0.40, 0.40, 0.20),
    ]
)  # fmt: skip

APPEARANCES = ("class", "varied")


def vary_appearance(room: Room, seed: int) -> Room:
    """Give ``room`` per-instance albedos from :data:`PALETTE` (seeded); returns the room."""
    rng = np.random.default_rng([int(seed), 3])
    inst = instance_of_triangles(room)
    piece = _triangle_pieces(room.triangles, len(room.vertices))
    # objects: one colour per instance; structure (-1): one colour per piece
    key = np.where(inst >= 0, inst, -1 - piece)
    groups, index = np.unique(key, return_inverse=True)
    colours = PALETTE[rng.integers(0, len(PALETTE), size=len(groups))]
    room.tri_albedo = colours[index]
    return room
