"""Reproducible odometry drift for tests and benchmarks (``tracking.odometry_noise_m`` /
``tracking.odometry_noise_deg``; both 0 = off, the default).

Loop closure and relocalisation need a run that drifts by a known, repeatable amount; on exact
synthetic depth sgtool barely drifts (ATE ~0.03 cm over 60 frames). With the keys set, every
tracking guess of frame i (the constant-velocity one and each odometry's) is moved, in its own
camera frame, by one rigid perturbation drawn from ``numpy.random.default_rng([seed,
NOISE_STREAM, i])``: a rotation vector ``deg2rad(odometry_noise_deg) (y + g)`` and a translation
``odometry_noise_m (y + h)``, with ``y`` the camera's y axis (down, about world vertical for the
synthetic path) and g, h ~ N(0, I). The mean part is a bias: a heading and height error that
adds up over the run (odometry against a reference frame inherits the reference's error), the
N(0, I) part is per-frame jitter. Never set them for real work.
"""

from __future__ import annotations

import numpy as np

#: random stream of the drift (the pipeline's own per-frame draws use ``[seed, i]``)
NOISE_STREAM = 271


def odometry_noise(seed: int, i: int, noise_m: float, noise_deg: float) -> np.ndarray | None:
    """[4, 4] float64 perturbation of frame ``i``'s guesses (``guess @ noise``), or None when
    both amplitudes are 0 (no draws, so a run without noise is unchanged bit for bit)."""
    if noise_m == 0 and noise_deg == 0:
        return None
    rng = np.random.default_rng([int(seed), NOISE_STREAM, int(i)])
    y = np.array([0.0, 1.0, 0.0])
    w = np.deg2rad(noise_deg) * (y + rng.standard_normal(3))  # rotation vector, radians
    t = noise_m * (y + rng.standard_normal(3))  # metres
    out = np.eye(4)
    theta = float(np.linalg.norm(w))
    if theta > 0:
        k = w / theta
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        out[:3, :3] = np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx
    out[:3, 3] = t
    return out
