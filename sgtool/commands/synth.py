"""`sgtool synth OUT`: write a procedural semantic room in the Replica NICE-SLAM layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console, plural


def synth(
    out: Annotated[Path, typer.Argument(help="Output folder (must not exist or be empty).")],
    frames: Annotated[int, typer.Option(help="Frames on the camera path.")] = 100,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 320,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 240,
    seed: Annotated[int, typer.Option(help="Seed of layout, textures, path and noise.")] = 0,
    depth_noise: Annotated[
        float, typer.Option(help="Std of Gaussian depth noise in metres (0 = off).")
    ] = 0.0,
    novel: Annotated[
        int, typer.Option(help="Extra held-out views with ground truth, written to OUT/novel/.")
    ] = 0,
    novel_placement: Annotated[
        str,
        typer.Option(
            "--novel-placement",
            help="near (between consecutive path poses, moved 3-8 cm, turned 1-4 degrees: "
            "views of what the path mapped) or far (a path pose moved 0.15-0.3 m, turned "
            "5-15 degrees: also sees unmapped parts; the earlier default).",
        ),
    ] = "near",
    label_noise: Annotated[
        float,
        typer.Option(
            "--label-noise",
            help="Labels with segmenter-like errors of strength P in [0, 1] (boundary shifts, "
            "wrong-class blobs, flicker); exact labels go to OUT/clean_labels/ for eval.",
        ),
    ] = 0.0,
    appearance: Annotated[
        str,
        typer.Option(
            "--appearance",
            help="class (one albedo per class) or varied (per object instance, from a palette "
            "shared by all classes, so colour does not give the class away).",
        ),
    ] = "class",
    speed: Annotated[
        float, typer.Option(help="Per-frame motion multiplier along the path (1 = default).")
    ] = 1.0,
    shake: Annotated[
        float,
        typer.Option(help="Hand-held jitter amplitude in metres (and shake / 1 m radians)."),
    ] = 0.0,
    laps: Annotated[
        int,
        typer.Option(
            help="Drive one closed loop around the room this many times, the frames spread "
            "over the laps, so later laps revisit the first one's views (1 = the default path)."
        ),
    ] = 1,
    kidnap: Annotated[
        str | None,
        typer.Option(
            help="Replace frames START..END-1, given as START:END (see --kidnap-mode); "
            "traj.txt keeps the true poses there.",
        ),
    ] = None,
    kidnap_mode: Annotated[
        str,
        typer.Option(
            "--kidnap-mode",
            help="zero (those frames get depth 0, colour kept) or other (frames of seed + 1's "
            "scene and path).",
        ),
    ] = "zero",
    overwrite: Annotated[bool, typer.Option(help="Replace OUT if it exists.")] = False,
) -> None:
    """Render a synthetic room (colour, depth, labels, poses, mesh); same seed, same bytes."""
    import time

    from rich.progress import Progress

    from sgtool.synth import SynthConfig, write_scene
    from sgtool.synth.writer import parse_frame_range

    cfg = SynthConfig(
        frames=frames, width=width, height=height, seed=seed, depth_noise=depth_noise, novel=novel,
        novel_placement=novel_placement,
        label_noise=label_noise, appearance=appearance, speed=speed, shake=shake, laps=laps,
        kidnap=parse_frame_range(kidnap) if kidnap is not None else None, kidnap_mode=kidnap_mode,
    )  # fmt: skip
    cfg.check()
    t0 = time.perf_counter()
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("rendering", total=frames)
        write_scene(
            out, cfg, overwrite=overwrite, progress=lambda i, n: bar.update(task, completed=i)
        )
    dt = time.perf_counter() - t0
    extra = f" + {plural(novel, 'novel view')} in {out / 'novel'}" if novel else ""
    console.print(
        f"wrote {plural(frames, 'frame')} ({width}x{height}){extra} to {out} in {dt:.1f} s",
        markup=False,
    )


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
