"""The 2D grid of a floor plan: square cells on the world xy plane (z up).

Cell (i, j) covers x in [x0 + i res, x0 + (i + 1) res), y in [y0 + j res, y0 + (j + 1) res).
Arrays are indexed ``[row, col]`` in *image* order like map.pgm: row 0 is the top (largest y),
so cell (i, j) is ``array[height - 1 - j, i]``. ``origin`` (x0, y0) is the world position of
the lower-left corner of the lower-left cell, which is what map_server's ``origin`` means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """``width`` x ``height`` cells of ``resolution`` metres from ``origin`` (x0, y0)."""

    origin: tuple[float, float]
    resolution: float
    width: int
    height: int

    @classmethod
    def around(
        cls,
        xy: np.ndarray,
        resolution: float,
        margin_cells: int = 2,
        phase: np.ndarray | None = None,
    ) -> Grid:
        """The grid covering ``xy`` [N, 2] plus ``margin_cells``; it starts half a cell
        outside the margin, so the outermost points (usually a wall) lie mid-cell rather than
        on a cell border, where a millimetre of noise would split them over two cells.

        ``phase`` [2] (metres, 0..resolution): put the cell borders at x, y = phase (mod
        resolution) instead (see :func:`border_phase`); the grid still covers ``xy``."""
        lo = xy.min(0) - (margin_cells + 0.5) * resolution
        if phase is not None:
            lo = np.floor((lo - phase) / resolution) * resolution + phase
        # rounded to the micrometre that map.yaml carries, so the files agree exactly
        origin = np.round(lo, 6)
        w, h = (np.floor((xy.max(0) - origin) / resolution) + margin_cells + 1).astype(int)
        return cls((float(origin[0]), float(origin[1])), resolution, int(w), int(h))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the image-order arrays."""
        return self.height, self.width

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image indices (rows [N], cols [N]) of points ``xy`` [N, 2] and an inside mask [N]."""
        i = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        j = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        inside = (i >= 0) & (i < self.width) & (j >= 0) & (j < self.height)
        return self.height - 1 - j, i, inside

    def lattice_keys(self, xy: np.ndarray) -> np.ndarray:
        """[N, 2] int64 (i, j) of points on this grid's infinite lattice (may be outside)."""
        return np.floor((xy - np.asarray(self.origin)) / self.resolution).astype(np.int64)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x [rows, cols] and y [rows, cols] of every cell centre (image order)."""
        cols = np.arange(self.width)
        rows = np.arange(self.height)
        x = self.origin[0] + (cols + 0.5) * self.resolution
        y = self.origin[1] + (self.height - 1 - rows + 0.5) * self.resolution
        return np.meshgrid(x, y)

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres (for matplotlib's imshow)."""
        x0, y0 = self.origin
        return (x0, x0 + self.width * self.resolution, y0, y0 + self.height * self.resolution)


def check_resolution(resolution: float) -> None:
    from sgtool.errors import ConfigError

    if not (math.isfinite(resolution) and 0.001 <= resolution <= 10):
        raise ConfigError(f"--resolution must be 0.001..10 metres; got {resolution}")


def border_phase(xy: np.ndarray, resolution: float, band_m: float = 0.005) -> np.ndarray:
    """[2] cell-border offsets (metres, 0..resolution) that put the fewest of ``xy`` [N, 2]
    within ``band_m`` of a border, per axis: walls are dense lines of points, and a wall on
    a border is split over two cells by millimetres of noise (a one-cell-thick wall becomes
    two). Candidates every millimetre (or resolution / 50 if finer)."""
    step = min(0.001, resolution / 50)
    n = max(1, int(round(resolution / step)))
    out = np.zeros(2)
    for a in range(2):
        t = np.mod(xy[:, a], resolution)
        hist = np.bincount(np.minimum((t / step).astype(np.int64), n - 1), minlength=n)
        k = int(np.ceil(band_m / step))
        # cost of a border at bin b: the points within k bins of it (circularly)
        win = np.convolve(np.concatenate([hist[-k:], hist, hist[:k]]), np.ones(2 * k), "valid")
        out[a] = int(np.argmin(win[:n])) * step
    return out
