"""`sgtool objects RUN`: object instances of the semantic map -> RUN/objects.json + PLYs;
with `--gt SCENE/objects.json`, instance precision / recall / centroid error / box IoU."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console

_SCORE = "Scoring"


def objects(
    run: Annotated[Path, typer.Argument(help="Run folder of `sgtool slam` (with semantics).")],
    min_gaussians: Annotated[int, typer.Option(help="Smallest instance, in Gaussians.")] = 30,
    eps: Annotated[
        float, typer.Option(help="Clustering distance in metres (DBSCAN radius / voxel edge).")
    ] = 0.08,
    method: Annotated[
        str, typer.Option(help="dbscan (Open3D) or voxel (connected components).")
    ] = "dbscan",
    min_opacity: Annotated[float, typer.Option(help="Ignore Gaussians below this opacity.")] = 0.1,
    gt: Annotated[
        Path | None,
        typer.Option(
            help="Ground-truth objects.json (e.g. of `sgtool synth`) to score against.",
            rich_help_panel=_SCORE,
        ),
    ] = None,
    json_out: Annotated[
        bool,
        typer.Option(
            "--json", help="Print one JSON line (the scores with --gt, else the objects)."
        ),
    ] = False,
) -> None:
    """Split the semantic map into object instances (walls, floor, ceiling stay structure)."""
    from sgtool.commands.common import resolve_device
    from sgtool.objects.from_run import objects_from_run, require_semantics, write_objects
    from sgtool.objects.instances import ExtractOptions
    from sgtool.objects.schema import read_objects_json
    from sgtool.run_folder import json_safe, load_run

    options = ExtractOptions(
        min_gaussians=min_gaussians, eps=eps, method=method, min_opacity=min_opacity
    )
    options.check()
    gt_objects = None
    if gt is not None:
        gt_objects, _ = read_objects_json(gt)  # bad --gt fails before anything is written
    loaded = load_run(run)
    require_semantics(loaded)
    found = objects_from_run(loaded, options, device=str(resolve_device()))
    paths = write_objects(loaded, found, options)
    if gt_objects is not None:
        score = score_run(loaded, found, gt_objects, gt)
        if json_out:
            print(json.dumps(json_safe(score.summary())))
        else:
            _print_score(score, gt)
        return
    if json_out:
        print(json.dumps(json_safe([o.to_json() for o in found])))
        return
    _print_table(found)
    console.print(f"wrote {len(found)} objects: {paths[0]} and {paths[1]}/", markup=False)


def score_run(loaded, found, gt_objects, gt_path: Path):
    """Score ``found`` against ``gt_objects``; the GT mesh beside the file gives "seen"."""
    import numpy as np

    from sgtool.objects.scoring import score_objects
    from sgtool.objects.visibility import SEEN_EXTENT, observed_extents
    from sgtool.run_folder import read_tum_trajectory

    mesh_path = Path(gt_path).parent / "mesh.ply"
    if mesh_path.is_file():
        from sgtool.export.meshio import read_mesh

        traj_gt = loaded.path / "trajectory_gt.txt"
        poses = read_tum_trajectory(traj_gt)[1] if traj_gt.is_file() else loaded.c2w
        extent, _ = observed_extents(gt_objects, read_mesh(mesh_path), loaded.camera, poses)
        seen = extent >= SEEN_EXTENT
    else:
        from sgtool.commands.common import err_console

        err_console.print(
            f"note: no {mesh_path} beside --gt, so every GT object counts as seen", markup=False
        )
        seen = np.ones(len(gt_objects), dtype=bool)
    return score_objects(found, gt_objects, seen)


def _print_table(found) -> None:
    from rich.table import Table

    table = Table(title="objects")
    for col in ("id", "class", "centroid (m)", "size (m)", "gaussians", "confidence"):
        table.add_column(col, justify="right" if col not in ("class",) else "left")
    for o in found:
        size = o.aabb.max - o.aabb.min
        table.add_row(
            str(o.id),
            o.class_name,
            ", ".join(f"{v:.2f}" for v in o.centroid),
            " x ".join(f"{v:.2f}" for v in size),
            str(o.num_gaussians),
            f"{o.confidence:.3f}",
        )
    console.print(table)


def _print_score(score, gt: Path) -> None:
    from rich.table import Table

    table = Table(title=f"objects vs {gt}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row("precision", f"{100 * score.precision:.1f} %")
    table.add_row("recall", f"{100 * score.recall:.1f} %")
    table.add_row("centroid error, median", f"{score.centroid_error_cm_median:.2f} cm")
    table.add_row("box IoU, median", f"{score.box_iou_median:.3f}")
    table.add_row(
        "matched / seen GT / predicted", f"{score.matched} / {score.seen} / {score.predicted}"
    )
    console.print(table)


def register(app: typer.Typer) -> None:
    app.command("objects")(objects)
