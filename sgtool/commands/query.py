"""`sgtool query RUN --class NAME`: the instances of a class in RUN/objects.json, nearest first."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console


def query(
    run: Annotated[Path, typer.Argument(help="Run folder with objects.json (`sgtool objects`).")],
    class_name: Annotated[str, typer.Option("--class", help="Class name, e.g. chair.")],
    near: Annotated[
        str | None,
        typer.Option(help="X,Y,Z in metres (world frame); default: the run's last camera."),
    ] = None,
    radius: Annotated[
        float | None, typer.Option(help="Only instances within R metres of the point.")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON line.")] = False,
) -> None:
    """List the instances of one class, nearest first (distance to the centroid)."""
    import numpy as np

    from sgtool.commands.parsing import parse_floats
    from sgtool.errors import ConfigError, RunFolderError
    from sgtool.objects.query import query as run_query
    from sgtool.objects.query import resolve_class
    from sgtool.objects.schema import OBJECTS_JSON, read_objects_json
    from sgtool.run_folder import read_tum_trajectory

    if radius is not None and not radius > 0:
        raise ConfigError(f"--radius must be > 0 metres; got {radius}")
    path = Path(run) / OBJECTS_JSON
    if not Path(run).is_dir():
        raise RunFolderError(f"{run}: no such run folder; pass the --out folder of `sgtool slam`")
    if not path.is_file():
        raise RunFolderError(f"{path}: missing; run `sgtool objects {run}` first")
    found, meta = read_objects_json(path)
    names = list(meta.get("class_names") or sorted({o.class_name for o in found}))
    cid = resolve_class(class_name, names, list(meta.get("structure_classes") or []))
    if near is not None:
        point = np.asarray(parse_floats(near, 3, "--near", "1.0,2.0,0.5"))
        where = "the given point"
    else:
        traj = Path(run) / "trajectory.txt"
        if not traj.is_file():
            raise RunFolderError(f"{traj}: missing; pass --near X,Y,Z")
        point = read_tum_trajectory(traj)[1][-1][:3, 3]
        where = "the last camera position"
    hits = run_query(found, cid, point, radius)
    if json_out:
        out = [{**o.to_json(), "distance_m": round(d, 6)} for o, d in hits]
        print(json.dumps(out))
        return
    if not hits:
        console.print(no_hits_line(names[cid], path, radius, where, point), markup=False)
        return
    from rich.table import Table

    table = Table(
        title=f"{names[cid]}: nearest first from {where} ({', '.join(f'{v:.2f}' for v in point)})"
    )
    for col in ("id", "distance (m)", "centroid (m)", "size (m)", "confidence"):
        table.add_column(col, justify="right")
    for o, d in hits:
        table.add_row(
            str(o.id),
            f"{d:.2f}",
            ", ".join(f"{v:.2f}" for v in o.centroid),
            " x ".join(f"{v:.2f}" for v in o.aabb.max - o.aabb.min),
            f"{o.confidence:.3f}",
        )
    console.print(table)


def no_hits_line(name: str, objects_json: Path, radius: float | None, where: str, point) -> str:
    """What `query` prints when no instance matches: none at all, or none within the radius."""
    if radius is None:
        return f"no {name} instances in {objects_json}"
    xyz = ", ".join(f"{v:.2f}" for v in point)
    return f"no {name} instances within {radius:g} m of {where} ({xyz})"


def register(app: typer.Typer) -> None:
    app.command("query")(query)
