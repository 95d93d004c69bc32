"""Occupancy IoU of a floor plan against a slice of the ground-truth mesh.

The GT mesh is sampled uniformly over its area (``SAMPLES_PER_CELL`` samples per cell area,
seeded); its floor is the 2nd percentile of the sample heights; a cell is GT-occupied when a
sample with height in the same band (above the GT floor) falls in it. Both sets live on the
floor plan's lattice (GT cells outside the plan's grid count as missed).

    occupancy_iou  |P and G| / |P or G| over occupied cells P (plan) and G (GT), 0..1
    cells          |P or G|
"""

from __future__ import annotations

import numpy as np

from sgtool.export.meshio import MeshData
from sgtool.floorplan.occupancy import Floorplan
from sgtool.floorplan.rosmap import CODE_OCCUPIED

SAMPLES_PER_CELL = 16


def gt_occupied_keys(mesh: MeshData, plan: Floorplan, seed: int = 0) -> tuple[np.ndarray, float]:
    """Unique lattice (i, j) [K, 2] of GT-occupied cells, and the GT floor height (metres)."""
    from sgtool.eval.reconstruction import sample_surface
    from sgtool.export.meshio import triangle_areas

    area = float(triangle_areas(mesh.vertices, mesh.faces).sum())
    n = int(min(4_000_000, max(10_000, SAMPLES_PER_CELL * area / plan.grid.resolution**2)))
    pts = sample_surface(mesh, n, seed).points
    floor_z = float(np.percentile(pts[:, 2], 2))
    lo, hi = floor_z + plan.band[0], floor_z + plan.band[1]
    sel = pts[(pts[:, 2] >= lo) & (pts[:, 2] <= hi)]
    return np.unique(plan.grid.lattice_keys(sel[:, :2]), axis=0), floor_z


def occupancy_iou(plan: Floorplan, mesh: MeshData, seed: int = 0) -> dict:
    """``{"occupancy_iou", "cells", "resolution_m"}`` (plus the counts behind them)."""
    g = plan.grid
    gt_keys, gt_floor = gt_occupied_keys(mesh, plan, seed)
    rows, cols = np.nonzero(plan.codes == CODE_OCCUPIED)
    pred_keys = np.stack([cols, g.height - 1 - rows], 1)
    enc = lambda k: k[:, 0] * (1 << 32) + k[:, 1]  # noqa: E731
    p, q = set(enc(pred_keys).tolist()), set(enc(gt_keys).tolist())
    inter, union = len(p & q), len(p | q)
    return {
        "occupancy_iou": inter / union if union else float("nan"),
        "cells": union,
        "resolution_m": g.resolution,
        "predicted_occupied": len(p),
        "gt_occupied": len(q),
        "gt_floor_z": gt_floor,
    }
