"""Per-phase wall-clock seconds of a SLAM run (``metrics.json`` -> ``timing_s``).

One :class:`PhaseTimer` is shared by the pipeline, its tracker and its mapper; each timed
block is ``with timer("track_render"): ...`` (``time.perf_counter``, about a microsecond per
block). Blocks never nest: every second of a step is in at most one phase, and ``other`` is
the rest of the run's ``seconds`` (what no block covers: semantics targets, the first frame's
back-projection, bookkeeping), so the phases add up to ``seconds``.

On CUDA the kernels run asynchronously: with ``sync=True`` (``sgtool slam --profile``) every
block ends with ``torch.cuda.synchronize()`` so that its time is its own; without it the
phases are where the host waited, which is cheap and still adds up. On CPU there is nothing
to synchronise.
"""

from __future__ import annotations

import time
from typing import Any

#: phases in metrics.json order (``other`` last, computed as the remainder)
PHASES = (
    "track_render",  # tracking: renders (forward) at the pose being optimised
    "track_loss",  # tracking: mask, loss, inlier share
    "track_backward",  # tracking: backward through loss and renderer
    "track_optimizer",  # tracking: Adam step, learning-rate schedule, backtracking
    "odometry",  # Open3D RGB-D odometry initial guess
    "map_render",
    "map_loss",
    "map_backward",
    "map_optimizer",
    "densify",  # render at the new pose + adding Gaussians
    "prune",
    "keyframes",  # keyframe window selection and keyframe creation
    "ba",  # bundle adjustment (all of it)
    "loop_detect",  # loop closure: keyframe descriptions, database, candidate retrieval
    "loop_verify",  # loop closure: registration of candidates (RANSAC + ICP)
    "loop_graph",  # loop closure: pose-graph solves
    "loop_correct",  # loop closure: moving poses and Gaussians, merging, mapping after a loop
    "relocalise",  # relocalisation of lost frames
    "io",  # reading / decoding frames, writing checkpoints
    "other",
)


class PhaseTimer:
    """Accumulates seconds per phase; ``with timer(name):`` times one block.

    Args:
        sync: call ``torch.cuda.synchronize()`` at the end of every block (CUDA profiling).
    """

    __slots__ = ("seconds", "sync", "_name", "_t0")

    def __init__(self, sync: bool = False) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(PHASES[:-1], 0.0)
        self.sync = sync
        self._name = ""
        self._t0 = 0.0

    def __call__(self, name: str) -> PhaseTimer:
        self._name = name
        return self

    def __enter__(self) -> PhaseTimer:
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.sync:
            import torch

            torch.cuda.synchronize()
        self.seconds[self._name] += time.perf_counter() - self._t0

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` to phase ``name`` (for time measured elsewhere)."""
        self.seconds[name] += seconds

    def table(self, total_s: float) -> dict[str, float]:
        """Every phase in :data:`PHASES` order, ``other`` = ``total_s`` minus the rest."""
        out = {k: self.seconds.get(k, 0.0) for k in PHASES[:-1]}
        out["other"] = max(0.0, total_s - sum(out.values()))
        return out

    def state(self) -> dict[str, float]:
        return dict(self.seconds)

    def load(self, state: dict[str, Any] | None) -> None:
        """Restore accumulated seconds from a checkpoint (unknown keys are ignored)."""
        for k, v in (state or {}).items():
            if k in self.seconds:
                self.seconds[k] = float(v)


def format_table(timing_s: dict[str, float], frames: int) -> str:
    """Aligned text table: phase, seconds, share of the total, milliseconds per frame."""
    total = sum(timing_s.values())
    n = max(frames, 1)
    w = max(len(k) for k in [*timing_s, "phase", "total"])
    lines = [f"{'phase':<{w}}  {'seconds':>9}  {'share':>6}  {'ms/frame':>9}"]
    for k, v in timing_s.items():
        share = 100.0 * v / total if total > 0 else 0.0
        lines.append(f"{k:<{w}}  {v:9.2f}  {share:5.1f}%  {1000 * v / n:9.1f}")
    lines.append(f"{'total':<{w}}  {total:9.2f}  {100.0:5.1f}%  {1000 * total / n:9.1f}")
    return "\n".join(lines)
