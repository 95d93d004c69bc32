"""The run folder contract: what `sgtool slam` writes and everything downstream reads.

    RUN/config.toml         full resolved config
    RUN/trajectory.txt      estimated c2w poses, TUM format (timestamp tx ty tz qx qy qz qw)
    RUN/trajectory_gt.txt   ground truth in the same format, when the sequence has it
    RUN/checkpoint.pt       map + poses + classifier + classes + frame index (atomic writes)
    RUN/metrics.json        frames, seconds, ... (see docs/outputs.md)

The checkpoint is a dict (torch.save) with these keys:
    version        sgtool version string
    map            GaussianMap.state_dict()
    c2w            [T, 4, 4] float64 estimated camera-to-world poses of frames 0..T-1
    timestamps     list[float] of length T
    keyframes      list[int] frame indices used as keyframes
    classifier     state_dict of the torch.nn.Linear(F, C) head, or None
    class_names    list[str] or None
    class_colors   list of (r, g, b) uint8, or None
    camera         Camera.to_dict() at the SLAM resolution
    next_frame     index of the next frame to process (== T when finished)
    config         resolved config as a plain dict
    sequence       {"path": str, "format": str, "start", "stride", "downscale", "crop"}
    extra          dict for module-specific state (optimiser state, rng, velocities ...)
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgtool.errors import RunFolderError
from sgtool.files import atomic_write_bytes
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap

CHECKPOINT = "checkpoint.pt"


@dataclass
class Run:
    """A loaded run folder. T frames."""

    path: Path
    map: GaussianMap
    c2w: np.ndarray  # [T, 4, 4] float64
    timestamps: list[float]
    keyframes: list[int]
    camera: Camera
    classifier: torch.nn.Linear | None
    class_names: list[str] | None
    class_colors: list[tuple[int, int, int]] | None
    config: dict
    sequence: dict
    next_frame: int
    extra: dict = field(default_factory=dict)

    def labels_of_gaussians(self) -> np.ndarray | None:
        """[N] int64 argmax of the classifier on each Gaussian's embedding, or None."""
        if self.classifier is None or len(self.map) == 0:
            return None
        with torch.no_grad():
            return self.classifier(self.map.embeddings.float()).argmax(-1).cpu().numpy()


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> Path:
    """Atomically write ``state`` (keys as in the module docstring) to RUN/checkpoint.pt.

    Serialised in memory first, so a full disk or a read-only folder raises OutputError (with
    the OS reason) and leaves the previous checkpoint valid."""
    buf = io.BytesIO()
    torch.save(state, buf)
    target = Path(run_dir) / CHECKPOINT
    atomic_write_bytes(target, buf.getvalue())
    return target


def load_checkpoint_dict(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / CHECKPOINT
    if not Path(run_dir).is_dir():
        raise RunFolderError(
            f"{run_dir}: no such run folder; pass the --out folder of `sgtool slam`"
        )
    if not path.is_file():
        raise RunFolderError(f"{path}: missing; run `sgtool slam ... --out {run_dir}` first")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise RunFolderError(
            f"{path}: unreadable checkpoint ({exc}); re-run `sgtool slam`"
        ) from exc


def load_run(run_dir: str | Path) -> Run:
    """Load RUN/checkpoint.pt into a :class:`Run` (CPU tensors)."""
    run_dir = Path(run_dir)
    ck = load_checkpoint_dict(run_dir)
    try:
        gmap = GaussianMap.from_state_dict(ck["map"])
        classifier = None
        if ck.get("classifier") is not None:
            w = ck["classifier"]["weight"]
            classifier = torch.nn.Linear(w.shape[1], w.shape[0])
            classifier.load_state_dict(ck["classifier"])
        colors = ck.get("class_colors")
        return Run(
            path=run_dir,
            map=gmap,
            c2w=np.asarray(ck["c2w"], dtype=np.float64).reshape(-1, 4, 4),
            timestamps=[float(t) for t in ck["timestamps"]],
            keyframes=[int(k) for k in ck.get("keyframes", [])],
            camera=Camera.from_dict(ck["camera"]),
            classifier=classifier,
            class_names=ck.get("class_names"),
            class_colors=[tuple(int(x) for x in c) for c in colors] if colors else None,
            config=ck.get("config", {}),
            sequence=ck.get("sequence", {}),
            next_frame=int(ck.get("next_frame", len(ck["timestamps"]))),
            extra=ck.get("extra", {}),
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise RunFolderError(
            f"{run_dir / CHECKPOINT}: not an sgtool checkpoint ({exc}); re-run `sgtool slam`"
        ) from exc


def newest_run(runs_root: Path = Path("runs")) -> Path:
    """The most recently modified run folder (with a checkpoint) under ``runs_root``."""
    cands = [p for p in Path(runs_root).glob("*") if (p / CHECKPOINT).is_file()]
    if not cands:
        raise RunFolderError(
            f"no run folders with a checkpoint under {runs_root}/; pass RUN explicitly"
        )
    return max(cands, key=lambda p: (p / CHECKPOINT).stat().st_mtime)


def write_tum_trajectory(path: Path, timestamps: list[float], c2w: np.ndarray) -> None:
    """Write c2w poses [T, 4, 4] as TUM lines ``timestamp tx ty tz qx qy qz qw`` (atomic)."""
    from sgtool.geometry.se3 import matrix_to_quaternion

    c2w = np.asarray(c2w, dtype=np.float64)
    q = matrix_to_quaternion(torch.from_numpy(c2w[:, :3, :3])).numpy()  # w x y z
    lines = [
        f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], qq[1], qq[2], qq[3], qq[0]))
        for t, p, qq in zip(timestamps, c2w, q, strict=True)
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file -> (timestamps [T], c2w [T, 4, 4])."""
    from sgtool.geometry.se3 import quaternion_to_matrix

    rows = []
    for ln, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        vals = line.split()
        if len(vals) != 8:
            raise RunFolderError(f"{path}:{ln}: expected 8 numbers (t tx ty tz qx qy qz qw)")
        try:
            rows.append([float(v) for v in vals])
        except ValueError as exc:
            raise RunFolderError(f"{path}:{ln}: not a number ({exc})") from exc
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    if not np.isfinite(a).all():
        raise RunFolderError(f"{path}: non-finite values in trajectory")
    q = torch.from_numpy(a[:, [7, 4, 5, 6]])
    c2w = np.tile(np.eye(4), (len(a), 1, 1))
    c2w[:, :3, :3] = quaternion_to_matrix(q).numpy()
    c2w[:, :3, 3] = a[:, 1:4]
    return a[:, 0], c2w


def json_safe(v: Any) -> Any:
    """Recursively make ``v`` strict JSON: NaN/inf -> None, numpy scalars/arrays -> Python."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, np.generic):
        return json_safe(v.item())
    if isinstance(v, np.ndarray):
        return json_safe(v.tolist())
    return v


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")
