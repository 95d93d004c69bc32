"""`sgtool bench ...`: speed and memory measurements that print JSON (never asserted in tests).

A typer sub-app, so later benchmarks are added as ``@bench_app.command("<thing>")``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import (
    console,
    err_console,
    recipe_option,
    resolve_device,
    set_option,
)
from sgtool.errors import ConfigError

bench_app = typer.Typer(
    help="Measure speed and memory (prints one JSON object per line with --json).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")


@bench_app.command("render")
def bench_render_cmd(
    backend: Annotated[
        list[str] | None,
        typer.Option(
            "--backend",
            help="Backend to measure (repeatable); default: every available one except dense.",
        ),
    ] = None,
    width: Annotated[int, typer.Option("--width", help="Image width in pixels.")] = 160,
    height: Annotated[int, typer.Option("--height", help="Image height in pixels.")] = 120,
    gaussians: Annotated[int, typer.Option("--gaussians", help="Number of Gaussians.")] = 20_000,
    features: Annotated[int, typer.Option("--features", help="Feature channels F.")] = 16,
    repeats: Annotated[int, typer.Option("--repeats", help="Timed runs at least (median).")] = 5,
    min_seconds: Annotated[
        float,
        typer.Option(
            "--min-seconds", help="Repeat until the timed runs add up to this (at most 1000 runs)."
        ),
    ] = 1.0,
    seed: Annotated[int, typer.Option("--seed", help="Scene seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """Forward + backward time and peak memory of render() on a fixed seeded scene.

    Scene: Gaussians in the view frustum at 1-5 m, on-screen sigma 0.5-2.5 px, opacity 0.2-1.

    Timings are medians after one warm-up run; the format is in docs/rendering.md.
    """
    import torch

    from sgtool.render import available_backends, resolve_backend
    from sgtool.render.bench_scene import bench_render, make_bench_scene

    for name, value, low in (
        ("--width", width, 1),
        ("--height", height, 1),
        ("--gaussians", gaussians, 0),
        ("--features", features, 0),
        ("--repeats", repeats, 1),
        ("--min-seconds", min_seconds, 0),
    ):
        if value < low:
            raise ConfigError(f"{name} must be at least {low}, got {value}")
    device = resolve_device()
    # default: every available backend that runs on this device (native is CPU-only, gsplat
    # CUDA-only; dense is O(pixels x Gaussians) and only for tiny scenes)
    device_only = {"cpu": "gsplat", "cuda": "native"}.get(device.type)
    names = backend or [b for b in available_backends() if b not in ("dense", device_only)]
    for name in names:
        if name == "auto":
            raise ConfigError("--backend auto is not measurable; name a backend, e.g. reference")
        resolve_backend(name, device)  # unknown or unavailable -> ConfigError
    if "dense" in names and width * height * gaussians > 20_000_000:
        raise ConfigError(
            "--backend dense needs pixels x gaussians floats; use at most 20 million "
            "(e.g. --width 64 --height 48 --gaussians 2000)"
        )

    rows = []
    for name in names:
        scene = make_bench_scene(width, height, gaussians, features, seed=seed, device=device)
        rows.append(bench_render(name, scene, repeats=repeats, min_seconds=min_seconds))
    reference = next((r for r in rows if r["backend"] == "reference"), None)
    for r in rows:  # speed relative to the reference measured in this same run
        if reference is not None and r is not reference and r["total_ms"] > 0:
            r["speedup_vs_reference"] = round(reference["total_ms"] / r["total_ms"], 1)
        if as_json:
            print(json.dumps(r), flush=True)
    if not as_json:
        from rich.table import Table

        table = Table(title=f"render {width}x{height}, {gaussians} Gaussians, F={features}")
        with_ratio = reference is not None
        cols = ("backend", "device", "forward ms", "backward ms", "total ms", "peak MB", "runs")
        for col in (*cols, "x reference") if with_ratio else cols:
            table.add_column(col, justify="left" if col in ("backend", "device") else "right")
        for r in rows:
            cells = [r["backend"], r["device"]]
            cells += [f"{r[k]:.1f}" for k in ("forward_ms", "backward_ms", "total_ms", "peak_mb")]
            cells.append(str(r["repeats"]))
            if with_ratio:  # the reference's own row reads 1.0
                cells.append(f"{r.get('speedup_vs_reference', 1.0):.1f}")
            table.add_row(*cells)
        console.print(table)
        simd = next((r["simd"] for r in rows if r.get("simd")), None)
        kernel = f"; native kernel: {simd}" if simd else ""
        console.print(f"torch threads: {torch.get_num_threads()}{kernel}")


@bench_app.command("losses")
def bench_losses_cmd(
    resolution: Annotated[
        list[str] | None,
        typer.Option(
            "--resolution",
            help="Image size WxH (repeatable); default: 160x120 (synthetic) and 156x116 (TUM).",
        ),
    ] = None,
    gaussians: Annotated[
        list[int] | None,
        typer.Option(
            "--gaussians", help="Gaussians of the Adam step (repeatable); default: 20000, 100000."
        ),
    ] = None,
    features: Annotated[int, typer.Option("--features", help="Feature channels F.")] = 16,
    repeats: Annotated[
        int, typer.Option("--repeats", help="Timed calls per version and case (median).")
    ] = 50,
    seed: Annotated[int, typer.Option("--seed", help="Input seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """Forward + backward ms of the SLAM losses and ms of one Adam step: torch vs fused native.

    Cases: tracking_loss, rgb_mapping_loss (L1 + SSIM), depth and feature L1 at each
    resolution; adam_step over the mapper's five parameter groups. The two versions run
    interleaved on the same inputs; the format is in docs/native.md.
    """
    import torch

    from sgtool.slam import fused
    from sgtool.slam.fused_bench import bench_losses

    sizes = []
    for text in resolution or ["160x120", "156x116"]:
        w, _, h = text.lower().partition("x")
        if not (w.isdigit() and h.isdigit()) or int(w) < 11 or int(h) < 11:
            raise ConfigError(
                f"--resolution {text!r} is not WxH with both at least 11 (SSIM's window), "
                "e.g. 160x120"
            )
        sizes.append((int(w), int(h)))
    for name, value, low in (("--features", features, 1), ("--repeats", repeats, 1)):
        if value < low:
            raise ConfigError(f"{name} must be at least {low}, got {value}")
    counts = gaussians if gaussians is not None else [20_000, 100_000]
    if any(n < 1 for n in counts):
        raise ConfigError(f"--gaussians must be at least 1, got {min(counts)}")
    if not fused.native_available():
        raise ConfigError(
            "the fused native kernels are unavailable (no C++ compiler or SGTOOL_NATIVE=0); "
            "install g++ and run `python -m sgtool.render.native --build`"
        )
    rows = bench_losses(sizes, counts, features=features, repeats=repeats, seed=seed)
    if as_json:
        for r in rows:
            print(json.dumps(r), flush=True)
        return
    from rich.table import Table

    table = Table(title="bench losses: torch vs fused (forward + backward; Adam: one step)")
    for col in ("case", "size", "torch ms", "fused ms", "x torch"):
        table.add_column(col, justify="left" if col in ("case", "size") else "right")
    for r in rows:
        table.add_row(
            r["case"], r["size"], f"{r['torch_ms']:.3f}", f"{r['fused_ms']:.3f}",
            f"{r['speedup']:.1f}",
        )  # fmt: skip
    console.print(table)
    console.print(f"torch threads: {torch.get_num_threads()}; {repeats} interleaved calls each")


@bench_app.command("seg")
def bench_seg_cmd(
    width: Annotated[int, typer.Option("--width", help="Frame width in pixels.")] = 160,
    height: Annotated[int, typer.Option("--height", help="Frame height in pixels.")] = 120,
    input_height: Annotated[
        int, typer.Option("--input-height", help="dinov2-head: backbone input height.")
    ] = 224,
    threads: Annotated[int, typer.Option("--threads", help="torch threads.")] = 2,
    repeats: Annotated[int, typer.Option("--repeats", help="Timed runs (median).")] = 3,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """Forward seconds per frame of the 2D segmenters: cnn, DINOv2 ViT-S/14 and ViT-B/14 + head."""
    from sgtool.semantics.bench import bench_segmenter

    for name, value in (("--width", width), ("--height", height), ("--threads", threads),
                        ("--repeats", repeats), ("--input-height", input_height)):  # fmt: skip
        if value < 1:
            raise ConfigError(f"{name} must be at least 1, got {value}")
    rows = [bench_segmenter("cnn", width, height, repeats=repeats, threads=threads)]
    for size in ("vits14", "vitb14"):
        rows.append(
            bench_segmenter("dinov2-head", width, height, backbone=size,
                            input_height=input_height, repeats=repeats, threads=threads)
        )  # fmt: skip
    for r in rows:
        if as_json:
            print(json.dumps(r), flush=True)
        else:
            what = r["arch"] + (
                f" {r['backbone']} at {r['input'][0]}x{r['input'][1]}" if "backbone" in r else ""
            )
            ms = r["seconds"] * 1000
            console.print(f"{what}: {ms:.0f} ms per {width}x{height} frame, {r['threads']} threads")


@bench_app.command("slam")
def bench_slam_cmd(
    seq: Annotated[Path, typer.Argument(help="RGB-D sequence folder (any supported format).")],
    peer: Annotated[
        list[str] | None,
        typer.Option(
            "--peer", help="Also run this system on the same frames (repeatable): open3d."
        ),
    ] = None,
    recipe: Annotated[str | None, recipe_option()] = None,
    set_: Annotated[list[str] | None, set_option()] = None,
    max_frames: Annotated[int | None, typer.Option(help="Use at most N frames.")] = None,
    format_: Annotated[
        str | None, typer.Option("--format", help="Dataset format (default: detected).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """sgtool SLAM and, with --peer open3d, Open3D's frame-to-frame RGB-D odometry on the same
    frames (the peer at full resolution), in one call: wall seconds and ATE per system.

    The format and the ratios are in docs/results.md.
    """
    from sgtool.commands.slam import build_config, choose_run_recipe
    from sgtool.data import open_sequence
    from sgtool.run_folder import json_safe
    from sgtool.slam.bench import PEERS, bench_slam

    for p in peer or []:
        if p not in PEERS:
            raise ConfigError(f"--peer {p!r} is not known; use one of: {', '.join(PEERS)}")
    if max_frames is not None and max_frames < 3:
        raise ConfigError(f"--max-frames must be at least 3 (ATE needs 3 poses), got {max_frames}")
    recipe, recipe_said = choose_run_recipe(seq, format_, recipe, resume=False)
    cfg = build_config(recipe, list(set_ or []), max_frames=max_frames)
    resolve_device(cfg.device)
    from sgtool.data import reader_options

    sequence = open_sequence(seq, format_, **reader_options(cfg.data))
    if not sequence.has_poses:
        raise ConfigError(f"{seq} has no ground-truth poses; bench slam needs them for the ATE")
    if recipe_said:
        err_console.print(recipe_said, markup=False, highlight=False)
    rows = bench_slam(cfg, sequence, list(peer or []))
    if as_json:
        for r in rows:
            print(json.dumps(json_safe(r)), flush=True)
        return
    from rich.table import Table

    table = Table(title=f"bench slam: {sequence.name}")
    cols = ("system", "frames", "resolution", "s/frame", "ATE RMSE cm", "ATE max cm")
    for col in cols:
        table.add_column(col, justify="left" if col == "system" else "right")
    for r in rows:
        res = "x".join(str(v) for v in r.get("resolution", []))
        table.add_row(
            r["system"], str(r["frames"]), res, f"{r['seconds_per_frame']:.3f}",
            f"{r['ate_rmse_cm']:.3f}", f"{r['ate_max_cm']:.3f}",
        )  # fmt: skip
    console.print(table)
    for k, v in rows[0].items():
        if "_ratio_vs_" in k:
            console.print(f"sgtool / {k.split('_vs_')[1]}: {k.split('_ratio')[0]} x{v:.3f}")


@bench_app.command("read")
def bench_read(
    seqs: Annotated[
        list[Path], typer.Argument(metavar="SEQ...", help="Sequences or recordings to read.")
    ],
    frames: Annotated[int, typer.Option(help="Read at most this many frames of each.")] = 20,
    downscale: Annotated[float, typer.Option(help="Resize factor the frames are read at.")] = 1.0,
    register_depth: Annotated[
        bool,
        typer.Option("--register-depth/--no-register-depth", help="As data.register_depth."),
    ] = True,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per line.")] = False,
) -> None:
    """Frames per second of decoding each sequence (open + read, registration included), side by
    side in one call; the first SEQ is the reference of the ratios."""
    from sgtool.data.bench import bench_read as run

    rows = run(seqs, frames=frames, downscale=downscale, register_depth=register_depth)
    if as_json:
        for r in rows:
            print(json.dumps(r), flush=True)
        return
    from rich.table import Table

    table = Table(title="bench read")
    for col in ("sequence", "format", "frames", "resolution", "open s", "frames/s", "x first"):
        table.add_column(col, justify="left" if col in ("sequence", "format") else "right")
    for r in rows:
        table.add_row(
            r["sequence"], r["format"], str(r["frames"]), "x".join(map(str, r["resolution"])),
            f"{r['open_seconds']:.3f}", f"{r['frames_per_second']:.2f}",
            f"{r['speed_vs_first']:.3f}",
        )  # fmt: skip
    console.print(table)
