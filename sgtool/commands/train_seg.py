"""`sgtool train-seg SEQ...`: train a 2D segmenter (cnn or dinov2-head) on labelled sequences."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

_DATA = "Data"
_TRAIN = "Training"


def train_seg_cmd(
    sequences: Annotated[
        list[Path], typer.Argument(help="Labelled sequence folders (any format sgtool reads).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Model file to write (e.g. model.pt).")],
    arch: Annotated[
        str, typer.Option("--arch", help="cnn (RGB-D U-Net) or dinov2-head (frozen DINOv2).")
    ] = "cnn",
    backbone_weights: Annotated[
        Path | None,
        typer.Option(
            "--backbone-weights",
            help="dinov2-head: local official DINOv2 weights (dinov2_vits14_pretrain.pth).",
        ),
    ] = None,
    backbone: Annotated[
        str,
        typer.Option("--backbone", help="dinov2-head: vits14 or vitb14.", rich_help_panel=_TRAIN),
    ] = "vits14",
    epochs: Annotated[int, typer.Option("--epochs", help="Passes over the training frames.")] = 15,
    batch_size: Annotated[
        int, typer.Option("--batch-size", help="Frames per step.", rich_help_panel=_TRAIN)
    ] = 8,
    lr: Annotated[
        float, typer.Option("--lr", help="AdamW learning rate.", rich_help_panel=_TRAIN)
    ] = 2e-3,
    val_every: Annotated[
        int,
        typer.Option(
            "--val-every",
            help="Hold out every k-th frame for validation (0: none).",
            rich_help_panel=_TRAIN,
        ),
    ] = 10,
    val: Annotated[
        list[Path] | None,
        typer.Option(
            "--val",
            help="Validate on these whole sequences (repeatable; --val-every is then unused): "
            "the mIoU on a new room, not on frames between training frames.",
            rich_help_panel=_TRAIN,
        ),
    ] = None,
    downscale: Annotated[
        float,
        typer.Option(
            "--downscale",
            help="Resize frames by this factor (0.5 = the synthetic SLAM size).",
            rich_help_panel=_DATA,
        ),
    ] = 0.5,
    stride: Annotated[
        int, typer.Option("--stride", help="Use every k-th frame.", rich_help_panel=_DATA)
    ] = 1,
    fmt: Annotated[
        str | None,
        typer.Option("--format", help="Dataset format; default: detected.", rich_help_panel=_DATA),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Random seed.", rich_help_panel=_TRAIN)] = 0,
    augment: Annotated[
        bool,
        typer.Option(
            "--augment/--no-augment",
            help="cnn: random left-right flips, colour-channel permutations and gains.",
            rich_help_panel=_TRAIN,
        ),
    ] = True,
) -> None:
    """Train a segmenter; writes the model file and MODEL.report.json (2D mIoU per epoch)."""
    import torch
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from sgtool.commands.common import console
    from sgtool.data import open_sequence
    from sgtool.errors import ConfigError
    from sgtool.files import atomic_write_bytes
    from sgtool.semantics.models import save_model
    from sgtool.semantics.train import TrainConfig, train_segmenter

    if arch not in ("cnn", "dinov2-head"):
        raise ConfigError(f"unknown --arch {arch!r}; use cnn or dinov2-head")
    if epochs < 1 or batch_size < 1:
        raise ConfigError("--epochs and --batch-size must be >= 1")
    if out.exists() and out.is_dir():
        raise ConfigError(f"--out {out} is a folder; give a file name such as {out / 'model.pt'}")
    cfg = TrainConfig(
        arch=arch, epochs=epochs, batch_size=batch_size, lr=lr, val_every=val_every,
        seed=seed, backbone=backbone, augment=augment,
    )  # fmt: skip
    seqs = [open_sequence(p, fmt, downscale=downscale, stride=stride) for p in sequences]
    val_seqs = [open_sequence(p, fmt, downscale=downscale, stride=stride) for p in val or []]
    torch.set_num_threads(max(1, torch.get_num_threads()))
    columns = [
        TextColumn("[bold]train-seg"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
    ]
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("train", total=None, info="")

        def progress(done: int, total: int, info: str) -> None:
            bar.update(task, completed=done, total=total, info=info)

        def on_epoch(e) -> None:  # printed as each epoch ends (also without a terminal)
            miou = "-" if e.val_miou is None else f"{e.val_miou:.1f}"
            bar.console.print(
                f"epoch {e.epoch:>3}  loss {e.train_loss:.4f}  val mIoU {miou} %  "
                f"({e.seconds:.1f} s)",
                markup=False,
            )

        model, report = train_segmenter(
            seqs, cfg, backbone_weights, progress, on_epoch, val_seqs or None
        )
    save_model(out, model, report.class_names, report.to_dict(), report.embedding_norm)
    report_path = out.with_name(out.name + ".report.json")
    atomic_write_bytes(report_path, json.dumps(report.to_dict(), indent=1).encode())
    console.print(
        f"model: {out} ({report.train_frames} training / {report.val_frames} validation frames, "
        f"{report.seconds:.0f} s); report: {report_path}"
    )


def register(app: typer.Typer) -> None:
    app.command("train-seg")(train_seg_cmd)
