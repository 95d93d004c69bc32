"""One sequence of a batch: slam (new, resumed or skipped), then eval and exports if asked.

Ray-free: the scheduler calls :func:`run_job` inside a Ray task, tests may call it directly.
Every step reuses the library code of `sgtool slam`, `sgtool eval` and `sgtool export`; a step
whose result is already in the run folder is skipped, so re-running a batch only does what is
missing. Failures never raise: they come back as a :class:`JobResult` with a one-line error,
and the traceback goes to the job's log file.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sgtool.batch.plan import JobSpec
from sgtool.errors import Interrupted

log = logging.getLogger(__name__)

#: run states of :func:`run_state`
NEW, INTERRUPTED, FINISHED = "new", "interrupted", "finished"
#: statuses of :class:`JobResult`
DONE, SKIPPED, FAILED = "done", "skipped", "failed"

Reporter = Callable[[str, str], None]  # (run name, phase) -> None


@dataclass
class JobResult:
    """What one sequence's job did; ``metrics`` is the run's metrics.json (possibly partial)."""

    name: str
    status: str  # done | skipped | failed
    steps: list[str] = field(default_factory=list)  # e.g. ["slam (resumed)", "eval", "mesh"]
    error: str | None = None  # one line, when failed
    metrics: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0


def one_line(exc: BaseException) -> str:
    """An exception as one line: a user error's own message, else ``Type: message``."""
    from sgtool.errors import SgtoolError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, SgtoolError):
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def read_metrics(run_dir: Path) -> dict[str, Any]:
    """RUN/metrics.json as a dict, or {} when it is missing or unreadable."""
    try:
        m = json.loads((Path(run_dir) / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return m if isinstance(m, dict) else {}


def build_job_config(spec: JobSpec, base: dict | None = None):
    """The SlamConfig of a job: recipe (default: the sequence's own) or a resumed run's
    config ``base``, then ``--set``, then the root ``--device``."""
    from sgtool.slam.run import build_config, default_recipe

    recipe = spec.recipe
    if recipe is None and base is None:
        recipe = default_recipe(Path(spec.seq), None)
    return build_config(recipe, list(spec.overrides), base=base, device=spec.device)


def run_config(spec: JobSpec):
    """The config slam runs ``spec`` with: an existing run's own ``config.toml`` plus ``--set``
    (what ``--resume`` uses), else the recipe's (:func:`build_job_config`)."""
    import tomllib

    run_dir = Path(spec.run_dir)
    if (run_dir / "checkpoint.pt").is_file() and (run_dir / "config.toml").is_file():
        try:
            base = tomllib.loads((run_dir / "config.toml").read_text())
        except (OSError, tomllib.TOMLDecodeError):
            base = None
        if base:
            return build_job_config(spec, base=base)
    return build_job_config(spec)


def expected_frames(seq_path: Path, cfg) -> int:
    """How many frames `sgtool slam` processes of ``seq_path`` under ``cfg`` (as the pipeline
    selects them: ``range(start, len, stride)``, at most ``max_frames``)."""
    from sgtool.data import open_sequence, reader_options

    d = cfg.data
    n = len(range(d.start, len(open_sequence(seq_path, **reader_options(d))), d.stride))
    return min(n, d.max_frames) if d.max_frames else n


def run_state(run_dir: Path, frames: int) -> str:
    """``finished``: metrics.json (written last by slam) counts at least ``frames`` frames
    next to a checkpoint; ``interrupted``: a checkpoint without that; ``new``: no checkpoint."""
    run_dir = Path(run_dir)
    if not (run_dir / "checkpoint.pt").is_file():
        return NEW
    done = read_metrics(run_dir).get("frames")
    return FINISHED if isinstance(done, int) and done >= frames else INTERRUPTED


def export_target(run_dir: Path, fmt: str) -> Path:
    """Default output of an export (``RUN/export/<name>``), as `sgtool export` writes it."""
    from sgtool.export.from_run import DEFAULT_NAMES, EXPORT_DIR

    return Path(run_dir) / EXPORT_DIR / DEFAULT_NAMES[fmt]


def _export_done(run_dir: Path, fmt: str) -> bool:
    p = export_target(run_dir, fmt)
    return p.is_file() or (p.is_dir() and any(p.iterdir()))


def pending_steps(spec: JobSpec) -> list[str]:
    """Steps of ``spec`` still to do (``slam``, ``eval``, export formats); [] = nothing.

    Used by the driver to leave finished sequences out of the Ray queue. A sequence that
    cannot be opened counts as pending, so its job reports the error."""
    run_dir = Path(spec.run_dir)
    try:
        state = run_state(run_dir, expected_frames(Path(spec.seq), run_config(spec)))
    except Exception:  # noqa: BLE001 - the job itself reports what is wrong
        return ["slam"]
    if state != FINISHED:
        return ["slam"]
    steps = []
    if spec.evaluate and "eval" not in read_metrics(run_dir):
        steps.append("eval")
    steps += [f for f in spec.exports if not _export_done(run_dir, f)]
    return steps


@contextlib.contextmanager
def _captured(log_path: Path) -> Iterator[Any]:
    """Send stdout, stderr and warnings-level logging of the job to ``log_path``."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", encoding="utf-8") as f:
        handler = logging.StreamHandler(f)
        handler.setLevel(logging.INFO)
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger()
        root.addHandler(handler)
        try:
            with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
                yield f
        finally:
            root.removeHandler(handler)


def _slam_step(spec: JobSpec, run_dir: Path, seq: Path) -> str | None:
    """Run, resume or skip slam; returns the step label, None when skipped."""
    from sgtool.run_folder import load_checkpoint_dict
    from sgtool.slam.run import run_slam

    state = run_state(run_dir, expected_frames(seq, run_config(spec)))
    if state == FINISHED:
        return None
    if state == INTERRUPTED:
        ck = load_checkpoint_dict(run_dir)
        cfg = build_job_config(spec, base=ck["config"])
        print("recipe: the run's own config.toml (resumed)", flush=True)  # into the job's log
        run_slam(seq, run_dir, cfg, resume=True, checkpoint=ck)
        return "slam (resumed)"
    cfg = build_job_config(spec)
    print(recipe_line(spec), flush=True)
    run_slam(seq, run_dir, cfg)
    return "slam"


def recipe_line(spec: JobSpec) -> str:
    """The job log's ``recipe: NAME (why)`` line, as `sgtool slam` prints it."""
    from sgtool.recipe_choice import recipe_for_sequence

    if spec.recipe is not None:
        return f"recipe: {spec.recipe} (--recipe)"
    choice = recipe_for_sequence(Path(spec.seq))
    return (
        "recipe: (the folder does not open)"
        if choice is None
        else (f"recipe: {choice.name} ({choice.reason})")
    )


def _eval_step(run_dir: Path, device: str) -> None:
    from sgtool.eval.protocol import evaluate_run, write_metrics
    from sgtool.eval.report import write_report

    result = evaluate_run(run_dir, device=device)
    write_metrics(run_dir, result)
    write_report(run_dir, result)


def _export_step(run_dir: Path, fmt: str, device: str) -> None:
    from sgtool.export import from_run
    from sgtool.run_folder import load_run

    loaded = load_run(run_dir)
    target = export_target(run_dir, fmt)
    if fmt == "ply":
        from_run.export_ply(loaded, target)
    elif fmt == "points":
        from_run.export_points(loaded, target)
    elif fmt == "colmap":
        from_run.export_colmap(loaded, target)
    else:
        from_run.export_mesh(loaded, target, device=device)


def run_job(spec: JobSpec, report: Reporter | None = None) -> JobResult:
    """Do what ``spec`` still needs; never raises for a bad sequence (see the module doc).

    Args:
        spec: the job (run folder, options).
        report: called as ``report(name, phase)`` when a step starts (phase: slam, eval, an
            export format) and with phase ``""`` at the end; for the progress display.
    """
    import torch

    t0 = time.perf_counter()
    torch.set_num_threads(spec.cpus)  # the native renderer uses torch's thread count too
    run_dir, seq = Path(spec.run_dir), Path(spec.seq)
    res = JobResult(spec.name, DONE)
    phase = "slam"

    def start(p: str) -> None:
        nonlocal phase
        phase = p
        if report is not None:
            report(spec.name, p)

    with _captured(Path(spec.log_path)) as logf:
        print(
            f"--- sgtool batch: {spec.name} ({seq}) at {time.strftime('%Y-%m-%d %H:%M:%S')}, "
            f"{torch.get_num_threads()} torch threads"
        )
        try:
            from sgtool.device import resolve_device

            start("slam")
            slam_label = _slam_step(spec, run_dir, seq)
            if slam_label:
                res.steps.append(slam_label)
            device = str(resolve_device(run_config(spec).device))
            metrics = read_metrics(run_dir)
            if spec.evaluate and (slam_label or "eval" not in metrics):
                start("eval")
                _eval_step(run_dir, device)
                res.steps.append("eval")
            for fmt in spec.exports:
                if slam_label or not _export_done(run_dir, fmt):
                    start(fmt)
                    _export_step(run_dir, fmt, device)
                    res.steps.append(fmt)
        except Interrupted:  # Ctrl-C (slam saved its checkpoint): not a failure of the sequence
            raise
        except Exception as exc:  # noqa: BLE001 - isolate the failure, keep the others going
            res.status = FAILED
            res.error = f"{phase}: {one_line(exc)}"
            traceback.print_exc(file=logf)
        if res.status != FAILED and not res.steps:
            res.status = SKIPPED
        res.metrics = read_metrics(run_dir)
        res.wall_s = time.perf_counter() - t0
        done = ", ".join(res.steps) or ("no step completed" if res.error else "nothing to do")
        print(f"--- {res.status} in {res.wall_s:.1f} s: {done}")
        if res.error:
            print(f"--- error: {res.error}")
    if report is not None:
        report(spec.name, "")
    return res
