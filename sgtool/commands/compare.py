"""`sgtool compare [RUN|MESH.ply] --gt mesh.ply`: reconstruction metrics against a GT mesh."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console, plural

log = logging.getLogger(__name__)


#: below this % of the GT surface seen by the run, compare says the totals cover unseen parts
SEEN_NOTE_BELOW = 95.0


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
    from sgtool.commands.common import resolve_device
    from sgtool.commands.export import resolve_run_dir
    from sgtool.eval.compare import check_options

    check_options(samples, threshold, align)
    if source is None or source.is_dir() or (not source.exists() and source.suffix == ""):
        source = resolve_run_dir(source)
    result = compare_and_print(
        source, gt, samples=samples, threshold=threshold, seed=seed, out=out, align=align,
        voxel_size=voxel_size, trunc=trunc, backend=backend, device=str(resolve_device()),
    )  # fmt: skip
    del result


def compare_and_print(source: Path, gt: Path, **options):
    """:func:`sgtool.api.compare` with the mesh-extraction progress and the tables printed."""
    from rich.progress import Progress

    from sgtool.api import compare as api_compare

    bar = Progress(console=console, transient=True)
    task = bar.add_task("rendering + fusing views", total=None)
    running = []  # Progress.stop prints a newline on a plain stdout, started or not

    def on_extract(run_dir: Path) -> None:
        console.print(
            f"extracting the mesh of {run_dir} (TSDF, voxel {options.get('voxel_size', 0.02)} m)",
            markup=False,
        )
        bar.start()
        running.append(True)

    def stop_bar() -> None:
        if running:
            running.clear()
            bar.stop()

    def progress(i: int, n: int) -> None:
        bar.update(task, completed=i, total=n)
        if i >= n:
            stop_bar()  # the views are fused; the comparison runs without the bar

    try:
        res = api_compare(source, gt, on_extract=on_extract, progress=progress, **options)
    finally:
        stop_bar()
    m = res.metrics
    _print_table(m, res.pred, gt)
    seen = m.get("seen")
    if seen and seen["fraction"] < SEEN_NOTE_BELOW and res.views is not None:
        what = "completion, recall and mIoU" if "miou" in m else "completion and recall"
        console.print(
            f"note: {what} cover the whole GT mesh, of which the run's "
            f"{plural(res.views, 'frame')} see {seen['fraction']:.0f}%; "
            "the 'seen part' rows cover only that part",
            markup=False,
        )
    console.print(
        f"wrote {res.out_dir / 'compare.json'} and heat maps "
        f"{Path(m['heatmaps']['accuracy']).name}, "
        f"{Path(m['heatmaps']['completion']).name}",
        markup=False,
    )
    return res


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
