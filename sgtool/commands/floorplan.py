"""`sgtool floorplan RUN`: a top-down semantic occupancy map in the ROS map_server format;
with `--gt SCENE/mesh.ply`, its occupancy IoU against a slice of the ground-truth mesh."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console

FLOOR_FROM = {
    "labels": "from the floor labels",
    "plane": "the dominant horizontal plane",
    "lowest points": "the lowest points",
}


def floorplan(
    run: Annotated[Path, typer.Argument(help="Run folder of `sgtool slam`.")],
    resolution: Annotated[float, typer.Option(help="Cell edge in metres.")] = 0.05,
    height_band: Annotated[
        str, typer.Option(help="LOW,HIGH metres above the floor that count as obstacles.")
    ] = "0.1,1.8",
    occupied_from: Annotated[
        str,
        typer.Option(help="views (the rendered surface) or gaussians (the centres)."),
    ] = "views",
    min_hits: Annotated[int, typer.Option(help="Surface points a cell needs to be occupied.")] = 2,
    backend: Annotated[str, typer.Option(help="Render backend for the views.")] = "auto",
    gt: Annotated[
        Path | None, typer.Option(help="Ground-truth mesh (e.g. SCENE/mesh.ply) to score against.")
    ] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line (the score with --gt).")
    ] = False,
) -> None:
    """Write RUN/floorplan/: map.pgm + map.yaml (map_server), semantic.png and semantic.npy."""
    from sgtool.commands.common import resolve_device
    from sgtool.commands.parsing import parse_floats
    from sgtool.floorplan.occupancy import FloorplanOptions, build_floorplan
    from sgtool.floorplan.outputs import write_floorplan
    from sgtool.run_folder import json_safe, load_run

    band = parse_floats(height_band, 2, "--height-band", "0.1,1.8")
    options = FloorplanOptions(
        resolution=resolution,
        band=(band[0], band[1]),
        occupied_from=occupied_from,
        min_hits=min_hits,
        backend=backend,
    )
    options.check()
    mesh = None
    if gt is not None:
        from sgtool.export.meshio import read_mesh

        mesh = read_mesh(gt, what="ground-truth mesh")
    loaded = load_run(run)
    plan = build_floorplan(loaded, options, device=str(resolve_device()))
    folder = write_floorplan(loaded.path, plan, semantic=loaded.classifier is not None)
    score = None
    if mesh is not None:
        from sgtool.floorplan.scoring import occupancy_iou

        score = occupancy_iou(plan, mesh, camera=loaded.camera, c2w=_gt_poses(loaded))
    if json_out:
        if score is not None:
            keys = ("occupancy_iou", "cells", "resolution_m")
            print(json.dumps(json_safe({k: score[k] for k in keys})))
        else:
            print(json.dumps(json_safe({"folder": str(folder), **plan.counts})))
        return
    g = plan.grid
    c = plan.counts
    console.print(
        f"wrote {folder}/ ({g.width} x {g.height} cells of {g.resolution:g} m, origin "
        f"({g.origin[0]:.2f}, {g.origin[1]:.2f}); floor at z = {plan.floor_z:.3f} m "
        f"({FLOOR_FROM[plan.floor_from]}{'' if plan.world_to_plan is None else ', levelled'}); "
        f"{c['occupied']} occupied, {c['free']} free, {c['unknown']} unknown, "
        f"from {c['views']} views)",
        markup=False,
    )
    if loaded.classifier is None:
        console.print("note: no semantics in this run, so no semantic.png / semantic.npy")
    if score is not None:
        console.print(
            f"occupancy IoU vs {gt}: {100 * score['occupancy_iou']:.1f} % over "
            f"{score['cells']} cells the run observed "
            f"({100 * score['occupancy_iou_whole']:.1f} % against the whole GT slice)",
            markup=False,
        )


def _gt_poses(loaded):
    """RUN/trajectory_gt.txt when present (GT poses see the GT mesh), else the estimates."""
    from sgtool.run_folder import read_tum_trajectory

    path = loaded.path / "trajectory_gt.txt"
    return read_tum_trajectory(path)[1] if path.is_file() else loaded.c2w


def register(app: typer.Typer) -> None:
    app.command("floorplan")(floorplan)
