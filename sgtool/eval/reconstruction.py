"""Reconstruction metrics of a predicted mesh against a ground-truth mesh (docs/compare.md).

Both surfaces are sampled (area-weighted, seeded); every sample's distance to the *other
surface* is the exact point-to-triangle distance (Open3D ``RaycastingScene``), so a mesh
compared with itself scores 0 whatever the sampling density.

    accuracy_cm          mean distance of prediction samples to the GT surface
    completion_cm        mean distance of GT samples to the predicted surface
    completion_ratio     % of GT samples within 5 cm of the prediction
    precision / recall   % of prediction / GT samples within the threshold (default 5 cm)
    fscore               2 P R / (P + R)

With labels on both meshes, every sample also takes the label of the nearest point of the
other surface (the triangle vertex with the largest barycentric weight), and per class c:

    accuracy_cm / completion_cm  as above over prediction / GT samples labelled c
    precision  P_c  % of prediction samples labelled c that lie within the threshold of the
                    GT surface AND whose nearest GT label is c
    recall     R_c  % of GT samples labelled c within the threshold of the prediction AND whose
                    nearest predicted label is c
    iou        IoU_c = P_c R_c / (P_c + R_c - P_c R_c), i.e. TP / (TP + FP + FN) with TP, FP
               counted on the prediction and TP, FN on the GT, each in its own sample density
    miou       mean IoU over the classes present in the GT samples

Samples labelled -1 (unlabelled) are left out of the per-class numbers.

Given the views of a run (``gt_seen``), the GT-side numbers are also reported over the *seen*
GT samples only (:mod:`sgtool.eval.visibility`), under ``seen``: ``fraction`` (% of GT samples
seen), ``completion_cm``, ``completion_ratio``, ``recall`` and, with labels, ``miou`` and
``label_accuracy`` (prediction samples all count: the prediction lies where the run looked).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sgtool.export.meshio import MeshData, triangle_areas

#: GT samples within this distance count towards the completion ratio (metres)
COMPLETION_RATIO_DIST = 0.05
DEFAULT_SAMPLES = 200_000
DEFAULT_THRESHOLD = 0.05
#: colour map and range of the error heat maps
HEATMAP_COLORMAP = "viridis"


@dataclass
class SurfaceSamples:
    """Points sampled on a mesh. S samples."""

    points: np.ndarray  # [S, 3] float64 metres
    labels: np.ndarray | None  # [S] int64, or None
    faces: np.ndarray  # [S] int64 triangle each sample lies on


def sample_surface(
    mesh: MeshData, n: int, seed: int | np.random.SeedSequence = 0
) -> SurfaceSamples:
    """``n`` points uniformly distributed over the surface area of ``mesh`` (seeded).

    Each triangle is picked with probability proportional to its area, then a uniform point in
    it (``a = 1 - sqrt(r1), b = sqrt(r1) (1 - r2), c = sqrt(r1) r2``). A sample's label is that
    of the triangle vertex with the largest barycentric weight.
    """
    rng = np.random.default_rng(seed)
    areas = triangle_areas(mesh.vertices, mesh.faces)
    total = areas.sum()
    if not total > 0:
        raise ValueError("mesh has zero surface area")
    tri = rng.choice(len(areas), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], 1)  # [n, 3]
    f = mesh.faces[tri]  # [n, 3]
    pts = np.einsum("nk,nkc->nc", w, mesh.vertices[f])
    labels = None
    if mesh.labels is not None:
        labels = mesh.labels[f[np.arange(n), w.argmax(1)]]
    return SurfaceSamples(pts, labels, tri)


class SurfaceDistance:
    """Exact point-to-surface queries against one mesh (Open3D RaycastingScene)."""

    def __init__(self, mesh: MeshData):
        import open3d as o3d

        from sgtool.export.meshio import to_open3d_tensor

        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(to_open3d_tensor(mesh))

    def query(
        self, points: np.ndarray, chunk: int = 500_000
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Distances [S] (metres) to the surface and the labels [S] at the closest points."""
        import open3d.core as o3c

        dist = np.empty(len(points), dtype=np.float64)
        labels = None if self.mesh.labels is None else np.empty(len(points), dtype=np.int64)
        for s in range(0, len(points), chunk):
            q = np.ascontiguousarray(points[s : s + chunk], dtype=np.float32)
            ans = self.scene.compute_closest_points(o3c.Tensor(q))
            closest = ans["points"].numpy().astype(np.float64)
            dist[s : s + chunk] = np.linalg.norm(points[s : s + chunk] - closest, axis=1)
            if labels is not None:
                tri = ans["primitive_ids"].numpy().astype(np.int64)
                uv = ans["primitive_uvs"].numpy().astype(np.float64)
                w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
                vid = self.mesh.faces[tri, w.argmax(1)]
                labels[s : s + chunk] = self.mesh.labels[vid]
        return dist, labels


def _unify_labels(pred: MeshData, gt: MeshData) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Pred and GT vertex labels in one id space, and the names of those ids.

    With class names on both sides, ids are matched by name (GT order first, then names only
    the prediction has); otherwise ids are taken as they are.
    """
    assert pred.labels is not None and gt.labels is not None
    pl, gl = pred.labels.astype(np.int64), gt.labels.astype(np.int64)
    if pred.class_names and gt.class_names:
        names = list(gt.class_names)
        for n in pred.class_names:
            if n not in names:
                names.append(n)
        lut = np.array([names.index(n) for n in pred.class_names] + [-1], dtype=np.int64)
        valid = (pl >= 0) & (pl < len(pred.class_names))
        pl = np.where(valid, lut[np.where(valid, pl, -1)], -1)
        gl = np.where((gl >= 0) & (gl < len(gt.class_names)), gl, -1)
        return pl, gl, names
    names_src = gt.class_names or pred.class_names or []
    c = int(max(pl.max(initial=-1), gl.max(initial=-1))) + 1
    names = [names_src[i] if i < len(names_src) else f"class_{i}" for i in range(c)]
    return pl, gl, names


def _pct(x: np.ndarray) -> float:
    return float(100.0 * x.mean()) if x.size else float("nan")


def _mean_cm(d: np.ndarray) -> float:
    return float(100.0 * d.mean()) if d.size else float("nan")


def compare_meshes(
    pred: MeshData,
    gt: MeshData,
    *,
    samples: int = DEFAULT_SAMPLES,
    threshold: float = DEFAULT_THRESHOLD,
    seed: int = 0,
    gt_seen: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Reconstruction metrics of ``pred`` against ``gt`` (module docstring).

    Args:
        samples: points sampled on each surface.
        threshold: precision / recall / F-score distance, metres.
        seed: sampling seed (prediction and GT use independent streams of it).
        gt_seen: optional ``points [S, 3] -> bool [S]``, the GT points the run saw; adds the
            ``seen`` section.

    Returns:
        (metrics, arrays): metrics is JSON-ready (distances in cm, ratios in percent);
        arrays holds the per-vertex distances ``pred_vertex_dist`` / ``gt_vertex_dist`` (m)
        for the heat maps.
    """
    if samples < 1:
        raise ValueError("samples must be >= 1")
    ss = np.random.SeedSequence(seed)
    s_pred, s_gt = ss.spawn(2)
    with_labels = pred.labels is not None and gt.labels is not None
    if with_labels:
        pl, gl, names = _unify_labels(pred, gt)
        pred = MeshData(pred.vertices, pred.faces, pred.colors, pl, names)
        gt = MeshData(gt.vertices, gt.faces, gt.colors, gl, names)
    else:
        pred = MeshData(pred.vertices, pred.faces, pred.colors)
        gt = MeshData(gt.vertices, gt.faces, gt.colors)
    sp = sample_surface(pred, samples, s_pred)
    sg = sample_surface(gt, samples, s_gt)
    to_gt, to_pred = SurfaceDistance(gt), SurfaceDistance(pred)
    d_p, lab_p_gt = to_gt.query(sp.points)  # prediction samples -> GT surface
    d_g, lab_g_pred = to_pred.query(sg.points)  # GT samples -> predicted surface
    prec = _pct(d_p <= threshold)
    rec = _pct(d_g <= threshold)
    metrics: dict = {
        "samples": samples,
        "seed": seed,
        "threshold_cm": 100.0 * threshold,
        "distance": "point-to-triangle (open3d RaycastingScene)",
        "accuracy_cm": _mean_cm(d_p),
        "completion_cm": _mean_cm(d_g),
        "accuracy_median_cm": float(100.0 * np.median(d_p)),
        "completion_median_cm": float(100.0 * np.median(d_g)),
        "completion_ratio": _pct(d_g <= COMPLETION_RATIO_DIST),
        "precision": prec,
        "recall": rec,
        "fscore": 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0,
        "pred_mesh": _mesh_stats(pred),
        "gt_mesh": _mesh_stats(gt),
    }
    if with_labels:
        metrics.update(
            _per_class(sp.labels, d_p, lab_p_gt, sg.labels, d_g, lab_g_pred, names, threshold)
        )
    if gt_seen is not None:
        seen = np.asarray(gt_seen(sg.points), dtype=bool)
        d_s = d_g[seen]
        part: dict = {
            "fraction": _pct(seen),
            "completion_cm": _mean_cm(d_s) if d_s.size else float("nan"),
            "completion_ratio": _pct(d_s <= COMPLETION_RATIO_DIST),
            "recall": _pct(d_s <= threshold),
        }
        if with_labels:
            pc = _per_class(sp.labels, d_p, lab_p_gt, sg.labels[seen], d_s, lab_g_pred[seen],
                            names, threshold)  # fmt: skip
            part.update(miou=pc["miou"], label_accuracy=pc["label_accuracy"])
        metrics["seen"] = part
    arrays = {
        "pred_vertex_dist": to_gt.query(pred.vertices)[0],
        "gt_vertex_dist": to_pred.query(gt.vertices)[0],
    }
    return metrics, arrays


def _mesh_stats(m: MeshData) -> dict:
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    return {
        "vertices": m.num_vertices,
        "triangles": m.num_faces,
        "area_m2": m.area(),
        "bbox_min": [float(x) for x in lo],
        "bbox_max": [float(x) for x in hi],
        "labelled": m.labels is not None,
    }


def _per_class(
    lab_p: np.ndarray,  # [S] labels of prediction samples
    d_p: np.ndarray,  # [S] their distances to GT
    lab_p_gt: np.ndarray,  # [S] GT labels at their closest GT points
    lab_g: np.ndarray,  # [S] labels of GT samples
    d_g: np.ndarray,
    lab_g_pred: np.ndarray,
    names: list[str],
    threshold: float,
) -> dict:
    per: dict[str, dict] = {}
    ious = []
    for c, name in enumerate(names):
        mp = lab_p == c
        mg = lab_g == c
        mp_known = mp & (lab_p_gt >= 0)  # GT void under a prediction sample: unknown
        if not mp.any() and not mg.any():
            continue
        p_c = _pct((d_p[mp_known] <= threshold) & (lab_p_gt[mp_known] == c))
        r_c = _pct((d_g[mg] <= threshold) & (lab_g_pred[mg] == c))
        if mp_known.any() and mg.any() and p_c + r_c > 0:
            p, r = p_c / 100.0, r_c / 100.0
            iou = 100.0 * p * r / (p + r - p * r)
        else:
            iou = 0.0
        per[name] = {
            "id": c,
            "accuracy_cm": _mean_cm(d_p[mp]),
            "completion_cm": _mean_cm(d_g[mg]),
            "precision": p_c,
            "recall": r_c,
            "iou": iou,
            "pred_samples": int(mp.sum()),
            "gt_samples": int(mg.sum()),
        }
        if mg.any():
            ious.append(iou)
    valid_g = lab_g >= 0
    agree = (d_g <= threshold) & (lab_g_pred == lab_g)
    return {
        "per_class": per,
        "miou": float(np.mean(ious)) if ious else float("nan"),
        "label_accuracy": _pct(agree[valid_g & (d_g <= threshold)]),
    }


def heatmap_colors(dist_m: np.ndarray, vmax_m: float) -> np.ndarray:
    """[V, 3] uint8 colours of distances on ``HEATMAP_COLORMAP`` over [0, vmax] (clipped)."""
    from matplotlib import colormaps

    t = np.clip(np.asarray(dist_m, dtype=np.float64) / vmax_m, 0.0, 1.0)
    rgba = colormaps[HEATMAP_COLORMAP](t)
    return np.clip(np.rint(rgba[:, :3] * 255.0), 0, 255).astype(np.uint8)


def heatmap_mesh(mesh: MeshData, dist_m: np.ndarray, vmax_m: float) -> MeshData:
    """``mesh`` coloured by ``dist_m`` [V], with ``quality`` = distance in cm."""
    return MeshData(
        mesh.vertices,
        mesh.faces,
        heatmap_colors(dist_m, vmax_m),
        None,
        None,
        quality=(100.0 * np.asarray(dist_m)).astype(np.float32),
    )


def heatmap_legend(vmax_m: float, stops: int = 6) -> dict:
    """What the heat-map colours mean (for compare.json)."""
    cm = np.linspace(0.0, 100.0 * vmax_m, stops)
    cols = heatmap_colors(cm / 100.0, vmax_m)
    return {
        "colormap": HEATMAP_COLORMAP,
        "min_cm": 0.0,
        "max_cm": float(100.0 * vmax_m),
        "clipped_above_max": True,
        "quality": "per-vertex distance to the other surface, cm",
        "stops": [[float(d), [int(x) for x in c]] for d, c in zip(cm, cols, strict=True)],
    }


def write_comparison(
    out_dir,
    pred: MeshData,
    gt: MeshData,
    *,
    samples: int = DEFAULT_SAMPLES,
    threshold: float = DEFAULT_THRESHOLD,
    seed: int = 0,
    info: dict | None = None,
    gt_seen: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict:
    """Compare, then write ``compare.json`` and the two heat maps into ``out_dir`` (atomic).

    ``heatmap_accuracy.ply`` is the prediction coloured by each vertex's distance to the GT;
    ``heatmap_completion.ply`` the GT coloured by its distance to the prediction (both with
    ``quality`` = distance in cm). Colours span 0 .. ``threshold`` (clipped above).

    Returns:
        the metrics dict written to compare.json (plus ``info`` and the heat-map legend).
    """
    from pathlib import Path

    from sgtool.export.meshio import write_mesh_ply
    from sgtool.run_folder import json_safe, write_json

    out_dir = Path(out_dir)
    metrics, arrays = compare_meshes(
        pred, gt, samples=samples, threshold=threshold, seed=seed, gt_seen=gt_seen
    )
    acc_path = out_dir / "heatmap_accuracy.ply"
    comp_path = out_dir / "heatmap_completion.ply"
    write_mesh_ply(acc_path, heatmap_mesh(pred, arrays["pred_vertex_dist"], threshold))
    write_mesh_ply(comp_path, heatmap_mesh(gt, arrays["gt_vertex_dist"], threshold))
    metrics = {**(info or {}), **metrics}
    metrics["heatmaps"] = {
        "accuracy": str(acc_path),
        "completion": str(comp_path),
        "legend": heatmap_legend(threshold),
    }
    write_json(out_dir / "compare.json", json_safe(metrics))
    return metrics
