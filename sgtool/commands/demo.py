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
    `sgtool export --format mesh` and `sgtool compare --align trajectory` by hand.
    """
    from sgtool.commands.slam import build_config, print_summary, run_slam
    from sgtool.errors import ConfigError
    from sgtool.render import resolve_backend
    from sgtool.synth import SynthConfig, write_scene

    if frames < 2:
        raise ConfigError("--frames must be at least 2")
    out = Path(out) if out else Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    scene, run = out / "scene", out / "run"
    t0 = time.perf_counter()
    cfg_s = SynthConfig(frames=frames, width=320, height=240, seed=seed)
    cfg_s.check()
    write_scene(scene, cfg_s, overwrite=True)
    console.print(
        f"synthesised {frames} frames (320x240) in {scene} ({time.perf_counter() - t0:.1f} s)"
    )
    overrides: list[str] = []
    cfg = build_config("synthetic", overrides)
    from sgtool.slam.pipeline import resolve_device

    if resolve_backend(cfg.render.backend, resolve_device(cfg.device)) == "reference":
        # the torch reference renderer is ~20x slower than the native one: keep the demo short
        cfg = build_config("synthetic", ["data.downscale=0.25"])
        console.print("note: native renderer unavailable; the demo runs at 80x60")
    if run.exists() and (run / "checkpoint.pt").exists():
        import shutil

        shutil.rmtree(run)
    run_dir, metrics = run_slam(scene, run, cfg)
    print_summary(metrics, run_dir, title="sgtool demo: SLAM")

    from sgtool.cli import app as root_app

    for fmt in ("ply", "mesh"):
        root_app(["export", str(run_dir), "--format", fmt], standalone_mode=False)
    # trajectory alignment: the mesh is compared in the frame ATE is computed in
    root_app(
        ["compare", str(run_dir), "--gt", str(scene / "mesh.ply"), "--align", "trajectory"],
        standalone_mode=False,
    )
    console.print(
        f"demo done in {time.perf_counter() - t0:.0f} s: scene {scene}, run folder {run_dir}, "
        f"exports in {run_dir / 'export'}, comparison in {run_dir / 'compare' / 'compare.json'}"
    )


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
