"""`sgtool compare [RUN|MESH.ply] --gt mesh.ply`: reconstruction metrics against a GT mesh."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from sgtool.commands.common import console, plural

if TYPE_CHECKING:  # numpy loads inside the command (`sgtool --help` stays fast)
    import numpy as np

log = logging.getLogger(__name__)


ALIGN_MODES = ("first", "trajectory", "none")
#: below this % of the GT surface seen by the run, compare says the totals cover unseen parts
SEEN_NOTE_BELOW = 95.0


def run_alignment(run_dir: Path, c2w: np.ndarray, mode: str) -> np.ndarray | None:
    """The 4x4 transform moving a run's mesh into the GT frame, or None (none / identity).

    ``first``: gt_c2w[0] @ inv(est_c2w[0]); ``trajectory``: the rigid least-squares fit of all
    estimated poses onto the ground truth (camera centres and the tips of their unit axes,
    Umeyama); both need RUN/trajectory_gt.txt (without it nothing is applied).
    """
    import numpy as np

    from sgtool.errors import ConfigError
    from sgtool.run_folder import read_tum_trajectory

    if mode not in ALIGN_MODES:
        raise ConfigError(f"unknown --align {mode!r}; use one of {', '.join(ALIGN_MODES)}")
    path = run_dir / "trajectory_gt.txt"
    if mode == "none" or not path.is_file() or len(c2w) == 0:
        return None
    _, gt = read_tum_trajectory(path)
    n = min(len(gt), len(c2w))
    if n == 0:
        return None
    if mode == "first":
        T = gt[0] @ np.linalg.inv(c2w[0])  # noqa: N806
    else:
        from sgtool.metrics.trajectory import align_rigid

        # camera centres alone leave the rotation about a straight path undetermined, so
        # each pose also contributes the points 1 m along its three axes
        def pts(p: np.ndarray) -> np.ndarray:
            return np.concatenate([p[:, :3, 3]] + [p[:, :3, 3] + p[:, :3, j] for j in range(3)])

        rot, t, _ = align_rigid(pts(c2w[:n]), pts(gt[:n]))
        T = np.eye(4)  # noqa: N806
        T[:3, :3], T[:3, 3] = rot, t
    if np.allclose(T, np.eye(4), atol=1e-9):
        return None
    return T


def _run_mesh(run_dir: Path, voxel_size: float, trunc: float | None, backend: str) -> Path:
    """RUN's extracted mesh (semantic one if present), made if missing or older than the run."""
    from sgtool.commands.common import resolve_device
    from sgtool.commands.export import run_export
    from sgtool.export.from_run import resolve_out, semantic_path
    from sgtool.run_folder import CHECKPOINT, load_run

    mesh_path = run_dir / "export" / "mesh.ply"
    ck = run_dir / CHECKPOINT
    fresh = mesh_path.is_file() and ck.is_file() and mesh_path.stat().st_mtime >= ck.stat().st_mtime
    if not fresh:
        run = load_run(run_dir)
        console.print(
            f"extracting the mesh of {run_dir} (TSDF, voxel {voxel_size} m)", markup=False
        )
        run_export(
            run,
            "mesh",
            resolve_out(run, "mesh", None),
            voxel_size=voxel_size,
            trunc=trunc,
            backend=backend,
            device=str(resolve_device()),
        )
    sem = semantic_path(mesh_path)
    if sem.is_file() and sem.stat().st_mtime >= ck.stat().st_mtime:
        return sem
    return mesh_path


def compare(
    gt: Annotated[Path, typer.Option("--gt", help="Ground-truth mesh (.ply).")],
    source: Annotated[
        Path | None,
        typer.Argument(help="Run folder or predicted mesh (.ply); default: newest run."),
    ] = None,
    samples: Annotated[int, typer.Option(help="Points sampled on each surface.")] = 200_000,
    threshold: Annotated[
        float, typer.Option(help="Precision/recall/F-score distance, metres.")
    ] = 0.05,
    seed: Annotated[int, typer.Option(help="Sampling seed.")] = 0,
    out: Annotated[
        Path | None,
        typer.Option(help="Folder for compare.json + heat maps (default RUN/compare)."),
    ] = None,
    align: Annotated[
        str,
        typer.Option(
            help="Runs: move the mesh into the GT frame by the first pose (gt_c2w[0] @ "
            "inv(est_c2w[0])), by a rigid fit of all poses, or not at all: "
            "first, trajectory or none."
        ),
    ] = "first",
    voxel_size: Annotated[
        float, typer.Option(help="TSDF voxel size if the run's mesh must be made, metres.")
    ] = 0.02,
    trunc: Annotated[float | None, typer.Option(help="TSDF truncation, metres.")] = None,
    backend: Annotated[str, typer.Option(help="Render backend for mesh extraction.")] = "auto",
) -> None:
    """Accuracy, completion, F-score (and per-class IoU) of a reconstruction vs a GT mesh."""
    from sgtool.commands.export import resolve_run_dir
    from sgtool.errors import ConfigError, RunFolderError
    from sgtool.eval.reconstruction import write_comparison
    from sgtool.export.meshio import read_mesh

    if samples < 1:
        raise ConfigError(f"--samples must be >= 1, got {samples}")
    if not threshold > 0:
        raise ConfigError(f"--threshold must be > 0 metres, got {threshold}")
    if align not in ALIGN_MODES:
        raise ConfigError(f"unknown --align {align!r}; use one of {', '.join(ALIGN_MODES)}")
    gt_mesh = read_mesh(gt, what="GT mesh")
    info: dict = {"gt": str(gt)}
    gt_seen = None
    if source is None or source.is_dir() or (not source.exists() and source.suffix == ""):
        run_dir = resolve_run_dir(source)
        if not run_dir.is_dir():
            raise RunFolderError(
                f"{run_dir}: no such run folder; pass the --out folder of `sgtool slam` or a mesh"
            )
        if not (run_dir / "checkpoint.pt").is_file():
            raise RunFolderError(
                f"{run_dir / 'checkpoint.pt'}: missing; run `sgtool slam ... --out {run_dir}` first"
            )
        mesh_path = _run_mesh(run_dir, voxel_size, trunc, backend)
        pred = read_mesh(mesh_path, what="predicted mesh")
        info["run"] = str(run_dir)
        from sgtool.run_folder import load_run

        run = load_run(run_dir)
        T = run_alignment(run_dir, run.c2w, align)  # noqa: N806
        if T is not None:
            pred = pred.transformed(T)
        views = run.c2w if T is None else T @ run.c2w

        def gt_seen(points, views=views, camera=run.camera):
            from sgtool.eval.visibility import seen_mask

            return seen_mask(points, gt_mesh, camera, views)

        info["align"] = align
        info["alignment"] = None if T is None else T.tolist()
        out_dir = out or run_dir / "compare"
    else:
        mesh_path = source
        pred = read_mesh(source, what="predicted mesh")
        out_dir = out or source.parent / "compare"
    info["pred"] = str(mesh_path)
    m = write_comparison(
        out_dir, pred, gt_mesh, samples=samples, threshold=threshold, seed=seed, info=info,
        gt_seen=gt_seen,
    )  # fmt: skip
    _print_table(m, mesh_path, gt)
    seen = m.get("seen")
    if seen and seen["fraction"] < SEEN_NOTE_BELOW:
        what = "completion, recall and mIoU" if "miou" in m else "completion and recall"
        console.print(
            f"note: {what} cover the whole GT mesh, of which the run's "
            f"{plural(len(views), 'frame')} see {seen['fraction']:.0f}%; "
            "the 'seen part' rows cover only that part",
            markup=False,
        )
    console.print(
        f"wrote {out_dir / 'compare.json'} and heat maps "
        f"{Path(m['heatmaps']['accuracy']).name}, "
        f"{Path(m['heatmaps']['completion']).name}",
        markup=False,
    )


def _print_table(m: dict, pred: Path, gt: Path) -> None:
    from rich.table import Table
    from rich.text import Text

    t = Table(title=Text(f"{pred} vs {gt}"))
    t.add_column("metric")
    t.add_column("value", justify="right")
    thr = m["threshold_cm"]
    rows = [
        ("accuracy (cm)", m["accuracy_cm"]),
        ("completion (cm)", m["completion_cm"]),
        ("completion ratio (% < 5 cm)", m["completion_ratio"]),
        (f"precision (% < {thr:g} cm)", m["precision"]),
        (f"recall (% < {thr:g} cm)", m["recall"]),
        ("F-score", m["fscore"]),
    ]
    if "miou" in m:
        rows += [("mIoU (%)", m["miou"]), ("label accuracy (%)", m["label_accuracy"])]
    seen = m.get("seen")
    if seen:
        rows += [
            ("GT seen by the run (%)", seen["fraction"]),
            ("completion, seen part (cm)", seen["completion_cm"]),
            (f"recall, seen part (% < {thr:g} cm)", seen["recall"]),
        ]
        if "miou" in seen:
            rows.append(("mIoU, seen part (%)", seen["miou"]))
    for name, v in rows:
        t.add_row(name, f"{v:.2f}" if v == v else "n/a")
    console.print(t)
    if m.get("per_class"):
        pc = Table(title="per class")
        for col in ("class", "acc (cm)", "comp (cm)", "P", "R", "IoU", "pred n", "GT n"):
            pc.add_column(col, justify="left" if col == "class" else "right")
        for name, c in m["per_class"].items():
            pc.add_row(
                name,
                *(
                    f"{c[k]:.2f}" if c[k] == c[k] else "-"
                    for k in ("accuracy_cm", "completion_cm", "precision", "recall", "iou")
                ),
                str(c["pred_samples"]),
                str(c["gt_samples"]),
            )
        console.print(pc)


def register(app: typer.Typer) -> None:
    app.command("compare")(compare)
