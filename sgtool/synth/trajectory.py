"""Smooth seeded camera paths inside the room (OpenCV camera axes, world z up)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def look_rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """[3, 3] camera-to-world rotation: forward at ``yaw`` (about world z, 0 = +x) and
    ``pitch`` (radians, positive up), then ``roll`` about the forward axis."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    cr, sr = np.cos(roll), np.sin(roll)
    right, down = cr * right + sr * down, -sr * right + cr * down
    return np.stack([right, down, f], 1)


def orbit_trajectory(
    room_size: np.ndarray, frames: int, seed: int = 0, speed: float = 1.0, shake: float = 0.0
) -> np.ndarray:
    """A slow look-around: the camera circles the room centre (radius ~0.45 m, ~2 cm per
    frame) at eye height with a little bobbing, turning ~1.3 degrees per frame while pitching
    gently. Frame k's pose depends only on (seed, k), so longer paths extend shorter ones.

    Args:
        speed: the path is sampled at times ``speed x k``: 2 moves twice as far per frame
            along the same curve (1 = the default path, bit for bit).
        shake: hand-held jitter amplitude in metres: every frame's centre is moved by
            ``shake x u`` and its orientation turned by ``shake / 1 m`` radians about an axis
            ``v``, with u, v independent per frame from N(0, I) clipped to [-2, 2] per
            component (seeded by ``(seed, k)``; 0 = off, no random draws).

    Returns:
        c2w: [frames, 4, 4] float64.
    """
    rng = np.random.default_rng([seed, 37])
    centre = np.array([room_size[0] / 2, room_size[1] / 2])
    rx, ry = rng.uniform(0.35, 0.55), rng.uniform(0.3, 0.45)
    w_orbit = rng.uniform(0.035, 0.05) * rng.choice([-1.0, 1.0])
    yaw_rate = np.deg2rad(rng.uniform(1.1, 1.5)) * rng.choice([-1.0, 1.0])
    ph = rng.uniform(0, 2 * np.pi, size=6)
    height = rng.uniform(1.3, 1.5)
    k = np.arange(frames, dtype=np.float64) * speed
    pos = np.stack(
        [
            centre[0] + rx * np.cos(w_orbit * k + ph[0]),
            centre[1] + ry * np.sin(w_orbit * k + ph[0]),
            height + 0.05 * np.sin(0.06 * k + ph[1]),
        ],
        1,
    )
    yaw = ph[2] + yaw_rate * k + 0.12 * np.sin(0.03 * k + ph[3])
    pitch = np.deg2rad(-16.0 + 8.0 * np.sin(0.025 * k + ph[4]))
    roll = np.deg2rad(2.0 * np.sin(0.04 * k + ph[5]))
    out = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        out[i, :3, :3] = look_rotation(yaw[i], pitch[i], roll[i])
        out[i, :3, 3] = pos[i]
    if shake > 0:
        for i in range(frames):
            out[i] = out[i] @ _jitter(seed, i, shake)
    return out


def lap_trajectory(
    room_size: np.ndarray, frames: int, laps: int, seed: int = 0, shake: float = 0.0
) -> np.ndarray:
    """A look-around that closes on itself: ``frames`` spread over ``laps`` laps of one loop
    (``frames / laps`` frames each), so every later lap comes back to the views of the first.

    One lap: the camera circles the room centre once on the seed's ellipse (the radii, height
    and phases of :func:`orbit_trajectory`) while turning once about the vertical (360
    degrees), with 3 bobs of 5 cm, 2 pitch swings (-24 to -8 degrees) and 3 roll wobbles of 2
    degrees: all periodic in the lap. Laps differ a little: the ellipse's centre wanders up to
    3 cm, its radii up to 4 %, the height 2 cm, the heading 2.5 degrees and the pitch 2 degrees,
    along sinusoids of 0.3-0.7 cycles per lap (seeded), so frame k + frames / laps is within a
    few centimetres and degrees of frame k, not on it. ``shake`` adds the per-frame jitter of
    :func:`orbit_trajectory` (same draws, seeded by ``(seed, k)``).

    Returns:
        c2w: [frames, 4, 4] float64.
    """
    rng = np.random.default_rng([seed, 37])  # the same draws as orbit_trajectory's first ones
    centre = np.array([room_size[0] / 2, room_size[1] / 2])
    rx, ry = rng.uniform(0.35, 0.55), rng.uniform(0.3, 0.45)
    orbit_sign = np.sign(rng.uniform(0.035, 0.05) * rng.choice([-1.0, 1.0]))
    yaw_sign = np.sign(rng.uniform(1.1, 1.5) * rng.choice([-1.0, 1.0]))
    ph = rng.uniform(0, 2 * np.pi, size=6)
    height = rng.uniform(1.3, 1.5)
    var = np.random.default_rng([seed, 38])
    freq = var.uniform(0.3, 0.7, size=6)  # cycles per lap of the lap-to-lap variations
    q = var.uniform(0, 2 * np.pi, size=6)
    t = np.arange(frames, dtype=np.float64) * laps / frames  # laps done at each frame
    theta = 2 * np.pi * t  # lap phase

    def wander(j: int, amplitude: float) -> np.ndarray:
        return amplitude * np.sin(2 * np.pi * freq[j] * t + q[j])

    scale = 1.0 + wander(2, 0.04)
    pos = np.stack(
        [
            centre[0] + wander(0, 0.03) + rx * scale * np.cos(orbit_sign * theta + ph[0]),
            centre[1] + wander(1, 0.03) + ry * scale * np.sin(orbit_sign * theta + ph[0]),
            height + wander(3, 0.02) + 0.05 * np.sin(3 * theta + ph[1]),
        ],
        1,
    )
    yaw = ph[2] + yaw_sign * theta + np.deg2rad(wander(4, 2.5)) + 0.12 * np.sin(theta + ph[3])
    pitch = np.deg2rad(-16.0 + 8.0 * np.sin(2 * theta + ph[4]) + wander(5, 2.0))
    roll = np.deg2rad(2.0 * np.sin(3 * theta + ph[5]))
    out = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        out[i, :3, :3] = look_rotation(yaw[i], pitch[i], roll[i])
        out[i, :3, 3] = pos[i]
        if shake > 0:
            out[i] = out[i] @ _jitter(seed, i, shake)
    return out


def _jitter(seed: int, k: int, shake: float) -> np.ndarray:
    """[4, 4] hand-held jitter of frame ``k`` in the camera frame (see ``orbit_trajectory``)."""
    r = np.random.default_rng([seed, 43, k])
    u = np.clip(r.standard_normal(3), -2.0, 2.0) * shake  # metres
    v = np.clip(r.standard_normal(3), -2.0, 2.0) * shake  # radians (shake / 1 m)
    theta = float(np.linalg.norm(v))
    out = np.eye(4)
    if theta > 0:
        a = v / theta
        kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        out[:3, :3] = np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx
    out[:3, 3] = u
    return out


#: where ``novel_views`` puts its poses (``sgtool synth --novel-placement``)
NOVEL_PLACEMENTS = ("near", "far")


def novel_views(
    path_c2w: np.ndarray,
    room_size: np.ndarray,
    n: int,
    seed: int = 0,
    placement: str = "near",
    seen_fraction: Callable[[np.ndarray], float] | None = None,
    min_seen: float = 0.995,
    max_tries: int = 50,
) -> np.ndarray:
    """``n`` held-out poses around the camera path (none of them is a path pose).

    ``near`` (the default): a pose between two consecutive path poses (centre interpolated
    linearly, forward axis spherically, at a fraction in [0.25, 0.75]), then moved 3-8 cm and
    turned 1-4 degrees in yaw and +-2 in pitch: it looks at what the path saw, so a map of the
    path can be judged on it (the held-out-view protocol of SplaTAM-style evaluations).
    With ``seen_fraction`` (``c2w -> fraction of the view the path saw``, see
    :class:`sgtool.synth.coverage.PathCoverage`) a near candidate is redrawn until at least
    ``min_seen`` of it was seen; after ``max_tries`` the best candidate is kept.
    ``far`` (the earlier default): a random path pose moved 0.15-0.3 m and
    turned 5-15 degrees; such views also see parts of the room the path never mapped.

    Returns:
        c2w: [n, 4, 4] float64, all inside the room (>= 0.8 m from the walls).
    """
    if placement not in NOVEL_PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r}; use {' or '.join(NOVEL_PLACEMENTS)}")
    rng = np.random.default_rng([seed, 41])
    out = np.tile(np.eye(4), (n, 1, 1))
    lo = np.array([0.8, 0.8, 1.0])
    hi = np.array([room_size[0] - 0.8, room_size[1] - 0.8, 1.8])
    far = placement == "far"
    check = seen_fraction is not None and not far
    for i in range(n):
        best, best_seen = None, -1.0
        for _ in range(max_tries if check else 1):
            c2w = _candidate(path_c2w, rng, far, lo, hi)
            seen = seen_fraction(c2w) if check else 1.0
            if seen > best_seen:
                best, best_seen = c2w, seen
            if seen >= min_seen:
                break
        out[i] = best
    return out


def _candidate(
    path_c2w: np.ndarray, rng: np.random.Generator, far: bool, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """One held-out pose drawn as :func:`novel_views` describes."""
    if far or len(path_c2w) < 2:
        base = path_c2w[rng.integers(len(path_c2w))]
        centre, f = base[:3, 3], base[:3, 2]
    else:
        k = int(rng.integers(len(path_c2w) - 1))
        u = rng.uniform(0.25, 0.75)
        a, b = path_c2w[k], path_c2w[k + 1]
        centre = (1 - u) * a[:3, 3] + u * b[:3, 3]
        f = _slerp(a[:3, 2], b[:3, 2], u)
    step = rng.normal(size=3)
    step *= (rng.uniform(0.15, 0.3) if far else rng.uniform(0.03, 0.08)) / np.linalg.norm(step)
    turn = rng.uniform(5, 15) if far else rng.uniform(1, 4)
    tilt = 5.0 if far else 2.0
    yaw = np.arctan2(f[1], f[0]) + np.deg2rad(turn) * rng.choice([-1, 1])
    pitch = np.arcsin(np.clip(f[2], -1, 1)) + np.deg2rad(rng.uniform(-tilt, tilt))
    c2w = np.eye(4)
    c2w[:3, :3] = look_rotation(yaw, pitch)
    c2w[:3, 3] = np.clip(centre + step, lo, hi)
    return c2w


def _slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Unit vector a fraction ``u`` of the way from unit vector ``a`` to ``b`` (on the sphere)."""
    omega = float(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0)))
    if omega < 1e-9:
        return a.copy()
    return (np.sin((1 - u) * omega) * a + np.sin(u * omega) * b) / np.sin(omega)
