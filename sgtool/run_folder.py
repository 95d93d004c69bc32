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
    extra          the SLAM loop's own state (:class:`SlamRecord`: per-frame stats, held-out
                   frames, recorded ground truth, keyframe poses, the loop closer's keyframe
                   database and pose graph, ...)

:class:`Checkpoint` and :class:`SlamRecord` are the typed view of that dict
(``Checkpoint.from_dict(d).to_dict()`` gives ``d``'s layout back); checkpoints of earlier
versions that lack newer ``extra`` keys load with their defaults.
"""

from __future__ import annotations

import dataclasses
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

#: ``extra`` keys a run can only be resumed with (older or foreign checkpoints lacking them
#: cannot continue exactly)
RESUME_KEYS = (
    "gt_c2w", "frame_stats", "track_losses", "scene_radius", "ba_seconds", "elapsed_s",
    "initialised",
)  # fmt: skip


@dataclass
class SlamRecord:
    """The checkpoint's ``extra``: what the SLAM loop keeps beyond the map and poses.

    T processed frames; K keyframes.
    """

    holdout: list[int] = field(default_factory=list)  # held-out frames among 0..T-1
    frame_stats: list[dict[str, Any]] = field(default_factory=list)  # T FrameStats as dicts
    track_losses: list[float] = field(default_factory=list)  # final loss of each good track
    gt_c2w: list[np.ndarray | None] = field(default_factory=list)  # T [4, 4] or None
    scene_radius: float = 0.0  # metres (max first-frame depth / 3)
    ba_seconds: float = 0.0
    elapsed_s: float = 0.0
    timing_s: dict[str, float] = field(default_factory=dict)  # seconds per phase so far
    initialised: bool = False
    backend: str = ""  # resolved render backend
    semantics: str = ""  # semantics.source
    prototypes: torch.Tensor | None = None  # [C, F] class prototypes (gt source)
    rng: dict[str, Any] = field(default_factory=dict)  # how randomness was seeded
    keyframe_c2w: list[torch.Tensor] | None = None  # K [4, 4] float32 (None: use c2w)
    ba_frames: list[int] = field(default_factory=list)  # frames kept for the next BA call
    loop: dict[str, Any] | None = None  # LoopCloser.state_dict(): keyframe database, pose
    # graph, tested candidates (None without loop closure)

    def skipped_frames(self) -> set[int]:
        """Frames without valid depth (never tracked nor mapped)."""
        return {int(s["index"]) for s in self.frame_stats if s.get("skipped")}

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], require: tuple[str, ...] = ()) -> SlamRecord:
        """From a checkpoint's ``extra``; missing keys take their defaults, except those in
        ``require`` (KeyError); unknown keys are ignored."""
        for key in require:
            if key not in d:
                raise KeyError(key)
        out = cls()
        for f in dataclasses.fields(cls):
            if d.get(f.name) is not None:
                setattr(out, f.name, d[f.name])
        out.holdout = [int(i) for i in out.holdout]
        out.track_losses = [float(x) for x in out.track_losses]
        out.gt_c2w = [None if g is None else np.asarray(g) for g in out.gt_c2w]
        out.scene_radius, out.ba_seconds = float(out.scene_radius), float(out.ba_seconds)
        out.elapsed_s, out.initialised = float(out.elapsed_s), bool(out.initialised)
        out.ba_frames = [int(i) for i in out.ba_frames]
        return out


@dataclass
class Checkpoint:
    """RUN/checkpoint.pt, typed (keys as in the module docstring). T frames."""

    version: str
    map: dict[str, torch.Tensor]  # GaussianMap.state_dict()
    c2w: np.ndarray  # [T, 4, 4] float64
    timestamps: list[float]
    keyframes: list[int]
    classifier: dict[str, torch.Tensor] | None
    class_names: list[str] | None
    class_colors: list[tuple[int, int, int]] | None
    camera: dict[str, Any]  # Camera.to_dict()
    next_frame: int
    config: dict[str, Any]
    sequence: dict[str, Any]
    extra: SlamRecord = field(default_factory=SlamRecord)

    def to_dict(self) -> dict[str, Any]:
        """The dict that is saved (``extra`` as a plain dict)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["extra"] = self.extra.to_dict()
        return d

    @classmethod
    def from_dict(cls, ck: dict[str, Any], require: tuple[str, ...] = ()) -> Checkpoint:
        """From a loaded checkpoint dict; ``require``: ``extra`` keys that must be present.

        Raises:
            KeyError, TypeError, ValueError: not an sgtool checkpoint (callers word the error).
        """
        return cls(
            version=str(ck.get("version", "")),
            map=ck["map"],
            c2w=np.asarray(ck["c2w"], dtype=np.float64).reshape(-1, 4, 4),
            timestamps=[float(t) for t in ck["timestamps"]],
            keyframes=[int(k) for k in ck.get("keyframes", [])],
            classifier=ck.get("classifier"),
            class_names=ck.get("class_names"),
            class_colors=ck.get("class_colors"),
            camera=ck["camera"],
            next_frame=int(ck.get("next_frame", len(ck["timestamps"]))),
            config=ck.get("config", {}),
            sequence=ck.get("sequence", {}),
            extra=SlamRecord.from_dict(ck.get("extra") or {}, require),
        )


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
    extra: dict = field(default_factory=dict)  # the checkpoint's raw ``extra``
    record: SlamRecord = field(default_factory=SlamRecord)  # ``extra``, typed

    def labels_of_gaussians(self) -> np.ndarray | None:
        """[N] int64 argmax of the classifier on each Gaussian's embedding, or None."""
        if self.classifier is None or len(self.map) == 0:
            return None
        with torch.no_grad():
            return self.classifier(self.map.embeddings.float()).argmax(-1).cpu().numpy()


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(run_dir: Path, state: Checkpoint | dict[str, Any]) -> Path:
    """Atomically write ``state`` (keys as in the module docstring) to RUN/checkpoint.pt.

    Serialised in memory first, so a full disk or a read-only folder raises OutputError (with
    the OS reason) and leaves the previous checkpoint valid."""
    if isinstance(state, Checkpoint):
        state = state.to_dict()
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
    raw = load_checkpoint_dict(run_dir)
    try:
        ck = Checkpoint.from_dict(raw)
        gmap = GaussianMap.from_state_dict(ck.map)
        classifier = None
        if ck.classifier is not None:
            w = ck.classifier["weight"]
            classifier = torch.nn.Linear(w.shape[1], w.shape[0])
            classifier.load_state_dict(ck.classifier)
        colors = ck.class_colors
        return Run(
            path=run_dir,
            map=gmap,
            c2w=ck.c2w,
            timestamps=ck.timestamps,
            keyframes=ck.keyframes,
            camera=Camera.from_dict(ck.camera),
            classifier=classifier,
            class_names=ck.class_names,
            class_colors=[tuple(int(x) for x in c) for c in colors] if colors else None,
            config=ck.config,
            sequence=ck.sequence,
            next_frame=ck.next_frame,
            extra=raw.get("extra", {}),
            record=ck.extra,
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
