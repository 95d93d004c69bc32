"""`sgtool info SEQ`: what a dataset folder holds, as sgtool reads it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console


def describe(seq, samples: int = 5) -> dict:
    """Summary of a Sequence: format, frames, camera, depth range (from ``samples`` frames
    spread over the sequence), ground truth present, classes, warnings."""
    import numpy as np

    n = len(seq)
    idx = (
        sorted(set(np.linspace(0, n - 1, min(samples, n)).round().astype(int).tolist()))
        if n
        else []
    )
    lo, hi, med, valid = [], [], [], []
    with_labels = 0
    for i in idx:
        f = seq[i]
        d = f.depth_m[f.depth_m > 0]
        valid.append(d.size / f.depth_m.size)
        if d.size:
            lo.append(float(d.min()))
            hi.append(float(d.max()))
            med.append(float(np.median(d)))
        with_labels += f.labels is not None
    cam = seq.camera
    raw = getattr(seq, "raw_camera", None)
    entries = getattr(seq, "entries", None)
    n_poses = sum(e.c2w is not None for e in entries) if entries is not None else None
    return {
        "path": str(seq.path),
        "format": seq.format_name,
        "frames": n,
        "raw_frames": getattr(seq, "num_raw_frames", n),
        "resolution": [cam.width, cam.height],
        "intrinsics": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
        "undistorted": bool(raw is not None and raw.distortion and any(raw.distortion)),
        "camera_preset": getattr(seq, "preset", None),
        "depth_scale": getattr(seq, "depth_scale", None),
        "depth_m": {
            "min": min(lo) if lo else None,
            "median": float(np.median(med)) if med else None,
            "max": max(hi) if hi else None,
            "valid_fraction": float(np.mean(valid)) if valid else None,
            "sampled_frames": idx,
        },
        "gt_poses": bool(seq.has_poses),
        "gt_poses_source": getattr(seq, "pose_source", None) if seq.has_poses else None,
        "frames_with_pose": n_poses,
        "dropped_frames": getattr(seq, "dropped_frames", None),
        "topics": (
            {"rgb": seq.rgb_topic, "depth": seq.depth_topic}
            if getattr(seq, "rgb_topic", None)
            else None
        ),
        "labels": bool(seq.has_labels),
        "mesh": str(seq.mesh_path) if seq.mesh_path else None,
        "classes": seq.class_names,
        "warnings": list(seq.warnings),
    }


def reader_overrides(overrides: list[str]) -> dict:
    """The reader options (``data.rgb_topic`` ...) of ``--set key=value`` overrides."""
    from sgtool.config import SlamConfig, apply_override
    from sgtool.data import READER_OPTIONS, reader_options
    from sgtool.errors import ConfigError

    cfg = SlamConfig()
    for ov in overrides:
        key = ov.split("=", 1)[0].strip()
        if key.removeprefix("data.") not in READER_OPTIONS or not key.startswith("data."):
            raise ConfigError(
                f"--set {key}: info takes only the reader keys "
                f"{', '.join('data.' + k for k in READER_OPTIONS)}"
            )
        apply_override(cfg, ov)
    return reader_options(cfg.data)


#: bad frames named in `info --check`'s error (the count says how many there are)
NAMED_BAD_FRAMES = 5


def check_frames(seq, progress=None) -> int:
    """Read every frame of ``seq`` (colour, depth, labels); returns how many were read.

    Raises DataError with how many frames are bad, the first :data:`NAMED_BAD_FRAMES` of them
    (index and colour file) and the first one's error (which names the file)."""
    from sgtool.errors import DataError

    bad: list[tuple[int, str]] = []
    n = len(seq)
    for i in range(n):
        try:
            seq[i]
        except DataError as exc:
            bad.append((i, str(exc)))
        if progress is not None:
            progress(i + 1, n)
    if bad:
        entries = getattr(seq, "entries", None)
        names = [
            f"{i} ({entries[i].rgb.name})" if entries is not None else str(i)
            for i, _ in bad[:NAMED_BAD_FRAMES]
        ]
        more = f" and {len(bad) - NAMED_BAD_FRAMES} more" if len(bad) > NAMED_BAD_FRAMES else ""
        raise DataError(
            f"{len(bad)} of {n} frames cannot be read: frame{'s' if len(bad) > 1 else ''} "
            f"{', '.join(names)}{more}; the first: {bad[0][1]} "
            "(fix or remove those frames before `sgtool slam`)"
        )
    return n


def info(
    seq_path: Annotated[
        Path, typer.Argument(metavar="SEQ", help="Dataset folder or recording file.")
    ],
    format: Annotated[  # noqa: A002
        str | None,
        typer.Option("--format", help="Dataset format (docs/data.md); default: detected."),
    ] = None,
    camera: Annotated[
        str | None,
        typer.Option(help="TUM intrinsics preset: freiburg1, freiburg2, freiburg3, ros."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    check: Annotated[
        bool,
        typer.Option(
            "--check", help="Read every frame (not only 5 samples) and report unreadable ones."
        ),
    ] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="KEY=VALUE",
            help="A data.* reader key, e.g. --set data.rgb_topic=/camera/rgb/image_color "
            "(repeatable; data.rgb_topic, data.depth_topic, data.max_time_diff_ms, "
            "data.register_depth).",
        ),
    ] = None,
) -> None:
    """Describe a sequence: format, frames, resolution, intrinsics, depth range, ground truth."""
    from sgtool.data import open_sequence

    seq = open_sequence(seq_path, format, camera=camera, **reader_overrides(set_ or []))
    checked = None
    if check:  # before the 5 samples of describe(): a bad sampled frame must not stop it first
        from rich.progress import Progress

        from sgtool.commands.common import err_console

        with Progress(console=err_console, transient=True) as bar:
            task = bar.add_task("reading frames", total=len(seq))
            checked = check_frames(seq, progress=lambda i, n: bar.update(task, completed=i))
    d = describe(seq)
    if checked is not None:
        d["frames_checked"] = checked
    if as_json:
        print(json.dumps(d, indent=2))
        return
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    k = d["intrinsics"]
    dep = d["depth_m"]
    lines = [
        f"sequence    {d['path']}",
        f"format      {d['format']}"
        + (f" (camera {d['camera_preset']})" if d["camera_preset"] else ""),
        f"frames      {d['frames']}",
        f"resolution  {d['resolution'][0]}x{d['resolution'][1]}",
        f"intrinsics  fx {k['fx']:.2f}  fy {k['fy']:.2f}  cx {k['cx']:.2f}  cy {k['cy']:.2f}"
        + ("  (images undistorted)" if d["undistorted"] else ""),
    ]
    if dep["min"] is not None:
        lines.append(
            f"depth       {dep['min']:.2f} - {dep['max']:.2f} m (median {dep['median']:.2f} m, "
            f"{100 * dep['valid_fraction']:.0f}% valid, "
            f"{len(dep['sampled_frames'])} frames sampled)"
        )
    else:
        lines.append("depth       no valid depth in the sampled frames")
    poses = yes(d["gt_poses"])
    if d["gt_poses"] and d["gt_poses_source"]:
        poses = d["gt_poses_source"]
        if poses == "device":
            poses += " (the recording device's own tracking, not SLAM's)"
    if d["gt_poses"] and d["frames_with_pose"] is not None and d["frames_with_pose"] < d["frames"]:
        poses += f" ({d['frames_with_pose']} of {d['frames']} frames)"
    lines += [
        f"gt poses    {poses}",
        *([f"topics      {d['topics']['rgb']}  {d['topics']['depth']}"] if d["topics"] else []),
        *(
            [f"dropped     {d['dropped_frames']} colour frames without a depth partner"]
            if d["dropped_frames"]
            else []
        ),
        f"labels      {yes(d['labels'])}",
        f"mesh        {d['mesh'] or 'no'}",
    ]
    if d["classes"]:
        lines.append(f"classes     {len(d['classes'])}: {', '.join(d['classes'])}")
    if check:
        lines.append(f"check       all {d['frames_checked']} frames read")
    for w in d["warnings"]:
        lines.append(f"warning     {w}")
    console.print("\n".join(lines), markup=False, highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    app.command("info")(info)
