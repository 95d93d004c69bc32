"""Occupancy IoU of a floor plan against a slice of the ground-truth mesh.

The GT mesh is sampled uniformly over its area (``SAMPLES_PER_CELL`` samples per cell area,
seeded); its floor is the 2nd percentile of the sample heights; a cell is GT-occupied when a
sample with height in the same band (above the GT floor) falls in it. Both sets live on the
floor plan's lattice (GT cells outside the plan's grid count as missed). With the run's
camera and poses given, G keeps only the cells with a sample the run observed (in some view's
image, not occluded: :func:`sgtool.objects.visibility.observed_mask`, for up to
``TESTED_PER_CELL`` random samples of each cell), as the object scores
keep only the objects the run saw; ``whole`` is the IoU against every GT cell.

    occupancy_iou  |P and G| / |P or G| over occupied cells P (plan) and G (GT), 0..1
    cells          |P or G|
"""

from __future__ import annotations

import numpy as np

from sgtool.export.meshio import MeshData
from sgtool.floorplan.occupancy import Floorplan
from sgtool.floorplan.rosmap import CODE_OCCUPIED

SAMPLES_PER_CELL = 16
#: GT samples per cell tested for "observed" (a wall cell holds ~500 in-band samples; with 4,
#: a third of the wall cells a run mapped counted as unobserved)
TESTED_PER_CELL = 32


def gt_occupied_keys(
    mesh: MeshData, plan: Floorplan, seed: int = 0, camera=None, c2w=None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Unique lattice (i, j) [K, 2] of GT-occupied cells, [K] bool observed by the views
    ``c2w`` (all True without them), and the GT floor height (metres)."""
    from sgtool.eval.reconstruction import sample_surface
    from sgtool.export.meshio import triangle_areas

    area = float(triangle_areas(mesh.vertices, mesh.faces).sum())
    n = int(min(4_000_000, max(10_000, SAMPLES_PER_CELL * area / plan.grid.resolution**2)))
    pts = sample_surface(mesh, n, seed).points
    # in the plan's frame (world unless the floor was levelled: Floorplan.world_to_plan)
    flat = pts if plan.world_to_plan is None else pts @ plan.world_to_plan.T
    floor_z = float(np.percentile(flat[:, 2], 2))
    lo, hi = floor_z + plan.band[0], floor_z + plan.band[1]
    band = (flat[:, 2] >= lo) & (flat[:, 2] <= hi)
    sel = pts[band]
    keys, inv = np.unique(plan.grid.lattice_keys(flat[band, :2]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    observed = np.ones(len(keys), dtype=bool)
    if camera is not None and c2w is not None:
        from sgtool.objects.visibility import observed_mask

        # up to TESTED_PER_CELL samples per cell, drawn at random (seeded), are tested
        perm = np.random.default_rng(seed).permutation(len(inv))
        order = perm[np.argsort(inv[perm], kind="stable")]
        first = np.searchsorted(inv[order], np.arange(len(keys)))
        rank = np.arange(len(order)) - first[inv[order]]
        test = order[rank < TESTED_PER_CELL]
        seen = observed_mask(sel[test], mesh, camera, c2w)
        observed = np.zeros(len(keys), dtype=bool)
        observed[inv[test[seen]]] = True
    return keys, observed, floor_z


def occupancy_iou(plan: Floorplan, mesh: MeshData, seed: int = 0, camera=None, c2w=None) -> dict:
    """``{"occupancy_iou", "cells", "resolution_m"}`` (plus the counts behind them and
    ``occupancy_iou_whole``, against every GT cell, observed or not)."""
    g = plan.grid
    gt_keys, observed, gt_floor = gt_occupied_keys(mesh, plan, seed, camera, c2w)
    rows, cols = np.nonzero(plan.codes == CODE_OCCUPIED)
    pred_keys = np.stack([cols, g.height - 1 - rows], 1)
    enc = lambda k: k[:, 0] * (1 << 32) + k[:, 1]  # noqa: E731
    p = set(enc(pred_keys).tolist())
    q = set(enc(gt_keys[observed]).tolist())
    q_all = set(enc(gt_keys).tolist())
    inter, union = len(p & q), len(p | q)
    whole = len(p | q_all)
    return {
        "occupancy_iou": inter / union if union else float("nan"),
        "cells": union,
        "resolution_m": g.resolution,
        "occupancy_iou_whole": len(p & q_all) / whole if whole else float("nan"),
        "predicted_occupied": len(p),
        "gt_occupied": len(q),
        "gt_occupied_whole": len(q_all),
        "gt_floor_z": gt_floor,
    }
