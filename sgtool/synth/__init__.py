"""Procedural semantic rooms rendered headless on the CPU (Open3D RaycastingScene).

``write_scene(out, SynthConfig(...))`` writes the Replica NICE-SLAM layout (docs/synth.md);
``build_room(seed)`` and ``RoomRenderer(room).render(camera, c2w)`` render any extra view
with exact colour, depth and labels.
"""

from sgtool.synth.render import RoomRenderer
from sgtool.synth.scene import CLASSES, LABEL_IGNORE_VALUE, Room, build_room
from sgtool.synth.trajectory import lap_trajectory, novel_views, orbit_trajectory
from sgtool.synth.writer import SynthConfig, synth_camera, write_scene

__all__ = [
    "CLASSES",
    "LABEL_IGNORE_VALUE",
    "Room",
    "RoomRenderer",
    "SynthConfig",
    "build_room",
    "lap_trajectory",
    "novel_views",
    "orbit_trajectory",
    "synth_camera",
    "write_scene",
]
