"""Synthetic keyframes for the loop-closure tests: the seeded synth room (``sgtool synth``'s
scene, ray-cast in memory at 160x120) along its orbit path, a keyframe every 10 frames."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

KEYFRAME_EVERY = 10
FRAMES = 200


@lru_cache(maxsize=1)
def scene():
    """(renderer, camera, path poses [FRAMES, 4, 4])."""
    from sgtool.synth.render import RoomRenderer
    from sgtool.synth.scene import build_room
    from sgtool.synth.trajectory import orbit_trajectory
    from sgtool.synth.writer import synth_camera

    room = build_room(0)
    return RoomRenderer(room), synth_camera(160, 120), orbit_trajectory(room.size, FRAMES, seed=0)


def render(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rgb [H, W, 3] float32 and depth [H, W] metres at ``c2w``."""
    renderer, camera, _ = scene()
    rgb, depth, _ = renderer.render(camera, c2w)
    return rgb, depth


def moved(c2w: np.ndarray, t_cam: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    """``c2w`` moved by ``t_cam`` (camera axes, metres) and turned ``yaw_deg`` about its y."""
    a = np.radians(yaw_deg)
    d = np.eye(4)
    d[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    d[:3, 3] = t_cam
    return c2w @ d


@lru_cache(maxsize=1)
def _keyframe_entries():
    from sgtool.slam.loop.database import KeyframeDatabase

    _, camera, poses = scene()
    db = KeyframeDatabase(camera)
    out = []
    for i in range(0, FRAMES, KEYFRAME_EVERY):
        rgb, depth = render(poses[i])
        out.append(db.describe(i, rgb, depth, poses[i]))
    return out


def keyframe_database(**kwargs):
    """A fresh database holding copies of the path's keyframes (ids 0, 10, ..., 190)."""
    from sgtool.slam.loop.database import KeyframeDatabase, KeyframeEntry

    db = KeyframeDatabase(scene()[1], **kwargs)
    for e in _keyframe_entries():
        db.add(KeyframeEntry.from_dict(e.to_dict()))
    return db
