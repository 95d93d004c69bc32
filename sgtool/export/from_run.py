"""Every export of a loaded run folder: what ``sgtool export`` and ``sgtool compare`` call.

Default outputs live in ``RUN/export/``: ``gaussians.ply``, ``points.ply``, ``mesh.ply`` +
``mesh_semantic.ply``, ``colmap/`` (and ``classes.json`` beside the PLYs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgtool.errors import ConfigError
from sgtool.export.mesh import TSDFOptions
from sgtool.run_folder import Run

FORMATS = ("ply", "points", "mesh", "colmap")
EXPORT_DIR = "export"
DEFAULT_NAMES = {
    "ply": "gaussians.ply",
    "points": "points.ply",
    "mesh": "mesh.ply",
    "colmap": "colmap",
}


@dataclass
class ExportResult:
    """Files written by one export and a few numbers to show."""

    format: str
    paths: list[Path]
    counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    return fmt


def resolve_out(run: Run, fmt: str, out: Path | None) -> Path:
    """The output path: ``--out`` (a folder gets the default file name), else RUN/export/."""
    name = DEFAULT_NAMES[fmt]
    if out is None:
        return run.path / EXPORT_DIR / name
    out = Path(out)
    if fmt == "colmap" and out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; the colmap export writes a folder")
    if fmt != "colmap" and (out.is_dir() or out.suffix == ""):
        return out / name
    if fmt != "colmap" and out.suffix.lower() != ".ply":
        raise ConfigError(f"--out {out}: the {fmt} export writes a .ply file; end it in .ply")
    return out


def semantic_path(mesh_path: Path) -> Path:
    """``mesh.ply`` -> ``mesh_semantic.ply`` (beside it)."""
    return mesh_path.with_name(f"{mesh_path.stem}_semantic{mesh_path.suffix}")


def view_poses(run: Run) -> tuple[list[int], np.ndarray]:
    """Frame indices and c2w [K, 4, 4] of the keyframes (all frames if none are listed)."""
    t = len(run.c2w)
    idx = [k for k in run.keyframes if 0 <= k < t] or list(range(t))
    return idx, run.c2w[idx]


def export_ply(run: Run, out: Path) -> ExportResult:
    from sgtool.export.ply import write_gaussian_ply

    labels = run.labels_of_gaussians()
    write_gaussian_ply(out, run.map, labels, run.class_names, run.class_colors)
    return ExportResult(
        "ply",
        [out, out.parent / "classes.json"],
        {"gaussians": len(run.map), "features": run.map.num_features},
    )


def export_points(run: Run, out: Path, color: str = "rgb") -> ExportResult:
    from sgtool.export.points import write_points_ply

    labels = run.labels_of_gaussians()
    write_points_ply(
        out,
        run.map.means.detach().cpu().numpy(),
        run.map.rgb.detach().cpu().numpy(),
        labels,
        run.class_names,
        run.class_colors,
        color=color,
    )
    return ExportResult("points", [out, out.parent / "classes.json"], {"points": len(run.map)})


def export_mesh(
    run: Run,
    out: Path,
    options: TSDFOptions | None = None,
    *,
    backend: str = "auto",
    render_scale: float = 1.0,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> ExportResult:
    """TSDF mesh (``out``) and, with a classifier, the semantic mesh beside it."""
    from sgtool.export.common import CLASSES_JSON, write_classes_json
    from sgtool.export.mesh import mesh_from_map, semantic_mesh
    from sgtool.export.meshio import write_mesh_ply
    from sgtool.render import Renderer

    if not render_scale > 0:
        raise ConfigError(f"--render-scale must be > 0, got {render_scale}")
    options = options or TSDFOptions()
    options.check()
    camera = run.camera if render_scale == 1.0 else run.camera.scaled(render_scale)
    _, poses = view_poses(run)
    gmap = run.map.to(device)
    renderer = Renderer.resolve(backend, gmap.device)
    mesh = mesh_from_map(gmap, camera, poses, options, renderer=renderer, progress=progress)
    labels = run.labels_of_gaussians()
    sem = None
    if labels is not None:
        sem = semantic_mesh(mesh, run.map, labels, run.class_names, run.class_colors)
    # write the semantic mesh first: compare treats mesh.ply as "the extraction is complete"
    paths = []
    if sem is not None:
        sp = semantic_path(out)
        write_mesh_ply(sp, sem)
        write_classes_json(
            out.parent / CLASSES_JSON,
            run.class_names,
            run.class_colors,
            len(run.class_names or []) or int(labels.max()) + 1,
        )
        paths += [sp, out.parent / CLASSES_JSON]
    write_mesh_ply(out, mesh)
    paths.insert(0, out)
    res = ExportResult(
        "mesh",
        paths,
        {"views": len(poses), "vertices": mesh.num_vertices, "triangles": mesh.num_faces},
    )
    if sem is None:
        res.notes.append("no classifier in this run, so no semantic mesh was written")
    return res


def export_colmap(run: Run, out: Path) -> ExportResult:
    from sgtool.export.colmap import write_colmap_model
    from sgtool.export.points import rgb_to_uint8

    t = len(run.c2w)
    write_colmap_model(
        out,
        run.camera,
        run.c2w,
        run.map.means.detach().cpu().numpy(),
        rgb_to_uint8(run.map.rgb.detach().cpu().numpy()),
        list(range(t)),
    )
    return ExportResult("colmap", [out], {"images": t, "points3D": len(run.map)})


def export_run(
    run: Run,
    fmt: str,
    out: Path | None = None,
    *,
    color: str = "rgb",
    voxel_size: float = 0.02,
    trunc: float | None = None,
    render_scale: float = 1.0,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> ExportResult:
    """One export of a loaded run: ``fmt`` in :data:`FORMATS`, to ``out`` (None: RUN/export/;
    a folder gets the default name). ``color``: points only; ``voxel_size`` / ``trunc``
    (metres), ``render_scale``, ``backend``, ``device`` and ``progress(i, n)``: mesh only."""
    check_format(fmt)
    target = resolve_out(run, fmt, out)
    if fmt == "ply":
        return export_ply(run, target)
    if fmt == "points":
        return export_points(run, target, color)
    if fmt == "colmap":
        return export_colmap(run, target)
    options = TSDFOptions(voxel_size=voxel_size, trunc=trunc)
    options.check()
    return export_mesh(
        run, target, options, backend=backend, render_scale=render_scale, device=device,
        progress=progress,
    )  # fmt: skip


def run_mesh_is_fresh(run_dir: Path) -> bool:
    """RUN/export/mesh.ply exists and is not older than the run's checkpoint."""
    from sgtool.run_folder import CHECKPOINT

    mesh_path, ck = Path(run_dir) / EXPORT_DIR / DEFAULT_NAMES["mesh"], Path(run_dir) / CHECKPOINT
    return mesh_path.is_file() and ck.is_file() and mesh_path.stat().st_mtime >= ck.stat().st_mtime


def ensure_run_mesh(
    run_dir: Path,
    *,
    voxel_size: float = 0.02,
    trunc: float | None = None,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    on_extract: Callable[[Path], None] | None = None,
) -> Path:
    """RUN's extracted mesh (the semantic one if present), made first (TSDF over the run's
    views; ``on_extract(run_dir)`` is called before) when missing or older than the
    checkpoint; returns the mesh path."""
    from sgtool.run_folder import CHECKPOINT, load_run

    run_dir = Path(run_dir)
    mesh_path = run_dir / EXPORT_DIR / DEFAULT_NAMES["mesh"]
    if not run_mesh_is_fresh(run_dir):
        if on_extract is not None:
            on_extract(run_dir)
        export_run(
            load_run(run_dir), "mesh", None, voxel_size=voxel_size, trunc=trunc,
            backend=backend, device=device, progress=progress,
        )  # fmt: skip
    sem, ck = semantic_path(mesh_path), run_dir / CHECKPOINT
    if sem.is_file() and sem.stat().st_mtime >= ck.stat().st_mtime:
        return sem
    return mesh_path
