"""`sgtool render RUN (--frame I | --poses FILE | --orbit N) --out DIR`: images from a run's map."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console, plural

_POSES = "Poses (choose one)"
_SIZE = "Image size (default: the SLAM resolution)"
MAX_SIDE = 8192


def output_camera(camera, width: int | None, height: int | None, scale: float | None):
    """The run's camera resized by --width/--height (one alone keeps the aspect) or --scale."""
    from sgtool.errors import ConfigError

    if scale is not None and (width is not None or height is not None):
        raise ConfigError("give --scale or --width/--height, not both")
    if scale is not None:
        if not scale > 0:
            raise ConfigError(f"--scale must be > 0, got {scale}")
        width, height = round(camera.width * scale), round(camera.height * scale)
    elif width is None and height is None:
        return camera
    elif height is None:
        height = round(camera.height * width / camera.width)
    elif width is None:
        width = round(camera.width * height / camera.height)
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise ConfigError(
            f"the image size {width}x{height} is outside 1..{MAX_SIDE} pixels a side; "
            "choose another --width/--height/--scale"
        )
    return camera.resized(width, height)


def render_cmd(
    run: Annotated[Path, typer.Argument(help="Run folder (`sgtool slam --out`).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    frame: Annotated[
        int | None,
        typer.Option(
            "--frame", help="Processed frame I at its estimated pose.", rich_help_panel=_POSES
        ),
    ] = None,
    poses: Annotated[
        Path | None,
        typer.Option(
            "--poses",
            help="TUM file of c2w poses in the run's world frame.",
            rich_help_panel=_POSES,
        ),
    ] = None,
    orbit: Annotated[
        int | None,
        typer.Option("--orbit", help="N poses circling the map centre.", rich_help_panel=_POSES),
    ] = None,
    mp4: Annotated[
        bool, typer.Option("--mp4", help="Also write rgb/depth/labels .mp4 (OpenCV).")
    ] = False,
    fps: Annotated[float, typer.Option(help="Frames per second of the mp4.")] = 10.0,
    depth_scale: Annotated[
        float,
        typer.Option(help="16-bit depth PNG units per metre: 1000 = mm, 6553.5 = Replica."),
    ] = 1000.0,
    backend: Annotated[
        str, typer.Option(help="Render backend: auto, reference, native, gsplat.")
    ] = "auto",
    width: Annotated[
        int | None,
        typer.Option(
            "--width",
            help="Image width in pixels (default: the SLAM resolution); alone, keeps the aspect.",
            rich_help_panel=_SIZE,
        ),
    ] = None,
    height: Annotated[
        int | None,
        typer.Option(
            "--height",
            help="Image height in pixels; alone, keeps the aspect.",
            rich_help_panel=_SIZE,
        ),
    ] = None,
    scale: Annotated[
        float | None,
        typer.Option(
            "--scale",
            help="Size as a factor of the SLAM resolution, e.g. 2.",
            rich_help_panel=_SIZE,
        ),
    ] = None,
) -> None:
    """Write colour, 16-bit depth (+ preview) and class-colour label images of a run's map."""
    from rich.progress import Progress

    from sgtool.commands.common import resolve_device
    from sgtool.errors import ConfigError
    from sgtool.eval.renders import orbit_poses, write_views
    from sgtool.run_folder import load_run, read_tum_trajectory

    chosen = [
        name
        for name, v in (("--frame", frame), ("--poses", poses), ("--orbit", orbit))
        if v is not None
    ]
    if len(chosen) != 1:
        raise ConfigError("give exactly one of --frame I, --poses FILE or --orbit N")
    if depth_scale <= 0:
        raise ConfigError(f"--depth-scale must be > 0, got {depth_scale}")
    r = load_run(run)
    camera = output_camera(r.camera, width, height, scale)
    if frame is not None:
        n = len(r.c2w)
        if not 0 <= frame < n:
            raise ConfigError(f"--frame {frame} is out of range; {run} has frames 0..{n - 1}")
        c2w = r.c2w[frame : frame + 1]
    elif poses is not None:
        if not poses.is_file():
            raise ConfigError(
                f"{poses}: poses file not found; give a TUM trajectory (t tx ty tz qx qy qz qw)"
            )
        _, c2w = read_tum_trajectory(poses)
        if len(c2w) == 0:
            raise ConfigError(
                f"{poses}: holds no poses; give a TUM trajectory (t tx ty tz qx qy qz qw)"
            )
    else:
        if orbit < 1:
            raise ConfigError(f"--orbit needs N >= 1, got {orbit}")
        c2w = orbit_poses(r, orbit)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("rendering", total=len(c2w))
        counts = write_views(
            r, c2w, out, depth_scale=depth_scale, mp4=mp4, fps=fps, backend=backend,
            device=resolve_device(), progress=lambda i, n: bar.update(task, completed=i),
            camera=camera,
        )  # fmt: skip
    videos = [k for k in counts if k.endswith(".mp4")]
    extra = f" and {', '.join(videos)}" if videos else ""
    console.print(
        f"rendered {plural(counts['poses'], 'view')} ({camera.width}x{camera.height}) "
        f"to {out}{extra}",
        markup=False,
    )


def register(app: typer.Typer) -> None:
    app.command("render")(render_cmd)
