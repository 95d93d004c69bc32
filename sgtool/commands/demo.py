"""`sgtool demo`: synthesise a small room, run SLAM, export the map, compare it with the GT mesh."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console


def demo(
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Folder for the scene and the run (default runs/demo-<time>)."),
    ] = None,
    frames: Annotated[int, typer.Option(help="Frames to synthesise and track.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic room.")] = 7,
) -> None:
    """Synthesise a room, run SLAM on it, export the map (PLY + mesh), compare with the GT mesh.

    The same as running `sgtool synth`, `sgtool slam`, `sgtool export --format ply`,
    `sgtool export --format mesh` and `sgtool compare --align trajectory` by hand; it calls
    the same library functions (sgtool.api).
    """
    from sgtool import api
    from sgtool.commands.common import resolve_device
    from sgtool.commands.compare import compare_and_print
    from sgtool.commands.export import print_export, run_export
    from sgtool.commands.slam import build_config, print_summary, run_slam
    from sgtool.errors import ConfigError
    from sgtool.render import resolve_backend

    if frames < 2:
        raise ConfigError("--frames must be at least 2")
    out = Path(out) if out else Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    scene, run = out / "scene", out / "run"
    t0 = time.perf_counter()
    api.synth(scene, frames=frames, width=320, height=240, seed=seed, overwrite=True)
    console.print(
        f"synthesised {frames} frames (320x240) in {scene} ({time.perf_counter() - t0:.1f} s)"
    )
    overrides: list[str] = []
    cfg = build_config("synthetic", overrides)
    device = resolve_device(cfg.device)
    if resolve_backend(cfg.render.backend, device) == "reference":
        # the torch reference renderer is ~20x slower than the native one: keep the demo short
        cfg = build_config("synthetic", ["data.downscale=0.25"])
        console.print("note: native renderer unavailable; the demo runs at 80x60")
    if run.exists() and (run / "checkpoint.pt").exists():
        import shutil

        shutil.rmtree(run)
    # api.run_slam with a progress bar
    run_dir, metrics = run_slam(scene, run, cfg, announce="recipe: synthetic (the demo's)")
    print_summary(metrics, run_dir, title="sgtool demo: SLAM")

    loaded = api.open_run(run_dir)
    for fmt in ("ply", "mesh"):
        print_export(run_export(loaded, fmt, None, device=str(resolve_device())))
    # trajectory alignment: the mesh is compared in the frame ATE is computed in
    compare_and_print(run_dir, scene / "mesh.ply", align="trajectory", device=str(resolve_device()))
    console.print(
        f"demo done in {time.perf_counter() - t0:.0f} s: scene {scene}, run folder {run_dir}, "
        f"exports in {run_dir / 'export'}, comparison in {run_dir / 'compare' / 'compare.json'}"
    )


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
