"""`sgtool batch SEQ... --out DIR`: many sequences on Ray, one run folder each, one summary.

Module level imports neither torch nor ray (`sgtool --help` stays fast); the command imports
them when it runs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import recipe_option, set_option

_INPUT = "Sequences"
_WORK = "Work per sequence"
_RAY = "Ray"


def batch(
    seqs: Annotated[
        list[Path] | None,
        typer.Argument(help="Sequence folders (any supported format).", show_default=False),
    ] = None,
    list_file: Annotated[
        Path | None,
        typer.Option(
            "--list",
            help="File with one sequence folder a line (# comments; relative to the file).",
            rich_help_panel=_INPUT,
        ),
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="Batch folder: a run folder per sequence, summary.csv and summary.md."
        ),
    ] = ...,
    recipe: Annotated[str | None, recipe_option(_WORK)] = None,
    set_: Annotated[list[str] | None, set_option(_WORK)] = None,
    evaluate: Annotated[
        bool,
        typer.Option("--eval", help="Run `sgtool eval` on each run.", rich_help_panel=_WORK),
    ] = False,
    export: Annotated[
        str | None,
        typer.Option(
            "--export",
            help="Exports after slam, comma list of ply, points, mesh, colmap.",
            rich_help_panel=_WORK,
        ),
    ] = None,  # fmt: skip
    address: Annotated[
        str | None,
        typer.Option(
            help="Existing Ray cluster: auto, HOST:PORT or ray://HOST:PORT "
            "(default: a private local Ray with all cores of this machine).",
            rich_help_panel=_RAY,
        ),
    ] = None,
    cpus_per_run: Annotated[
        int,
        typer.Option(
            help="CPUs (torch threads) each sequence task reserves.", rich_help_panel=_RAY
        ),
    ] = 1,
    gpus_per_run: Annotated[
        float,
        typer.Option(
            help="GPUs each task reserves (0: Ray hides the GPUs, runs use the CPU).",
            rich_help_panel=_RAY,
        ),
    ] = 0.0,
    local_cpus: Annotated[
        int | None,
        typer.Option(
            help="CPUs of the local Ray instance (default: all cores of this machine).",
            rich_help_panel=_RAY,
        ),
    ] = None,
) -> None:
    """Run slam (then eval / exports) on many sequences as Ray tasks; finished runs are skipped,
    interrupted ones resumed. Exit 1 when any sequence failed (see DIR/summary.md)."""
    run_batch(
        seqs=list(seqs or []),
        list_file=list_file,
        out=out,
        recipe=recipe,
        overrides=tuple(set_ or []),
        evaluate=evaluate,
        export=export,
        address=address,
        cpus_per_run=cpus_per_run,
        gpus_per_run=gpus_per_run,
        local_cpus=local_cpus,
    )


def run_batch(
    *,
    seqs: list[Path],
    list_file: Path | None,
    out: Path,
    recipe: str | None,
    overrides: tuple[str, ...],
    evaluate: bool,
    export: str | None,
    address: str | None,
    cpus_per_run: int,
    gpus_per_run: float,
    local_cpus: int | None,
) -> None:
    """Plan, run what is pending on Ray with a live display, write the summary.

    Raises BatchFailedError (exit 1) when any sequence failed."""
    from sgtool.batch import job as jobs
    from sgtool.batch.plan import make_specs, parse_exports, read_list
    from sgtool.batch.scheduler import connect, import_ray, run_jobs
    from sgtool.batch.summary import counts, write_summary
    from sgtool.commands.common import STATE, console, err_console
    from sgtool.commands.slam import build_config
    from sgtool.errors import BatchFailedError, ConfigError

    if list_file is not None:
        seqs = seqs + read_list(list_file)
    if gpus_per_run < 0:
        raise ConfigError(f"--gpus-per-run must be >= 0, got {gpus_per_run}")
    if local_cpus is not None and (local_cpus < 1 or address is not None):
        raise ConfigError("--local-cpus takes N >= 1 and only without --address")
    if address is None and cpus_per_run > (local := local_cpus or os.cpu_count() or 1):
        raise ConfigError(
            f"--cpus-per-run {cpus_per_run} is more than the {local} CPUs of the local Ray "
            "instance; lower it (or raise --local-cpus)"
        )
    build_config(recipe, list(overrides))  # recipe and --set typos: exit 2 before any work
    specs = make_specs(
        seqs, out, recipe=recipe, overrides=overrides, device=STATE.device,
        evaluate=evaluate, exports=parse_exports(export), cpus=cpus_per_run,
    )  # fmt: skip
    import_ray(local=address is None)  # a missing extra is reported before any work
    results: dict[str, jobs.JobResult] = {}
    todo = []
    for spec in specs:
        if jobs.pending_steps(spec):
            todo.append(spec)
        else:
            results[spec.name] = jobs.JobResult(
                spec.name, jobs.SKIPPED, metrics=jobs.read_metrics(Path(spec.run_dir))
            )
    skipped = len(results)
    if skipped:
        console.print(f"{skipped} of {len(specs)} sequences already finished; skipping them")
    interrupted = False
    if todo:
        try:
            _run_live(todo, results, address, local_cpus, gpus_per_run, connect, run_jobs)
        except KeyboardInterrupt:
            interrupted = True
    ordered = [results.get(s.name) or jobs.JobResult(s.name, "interrupted") for s in specs]
    csv_path, md_path = write_summary(out, ordered)
    _print_table(ordered)
    c = counts(ordered)
    console.print(
        f"{c['done']} done, {c['skipped']} skipped, {c['failed']} failed; "
        f"summary: {md_path} and {csv_path}",
        markup=False, highlight=False,
    )  # fmt: skip
    if interrupted:
        err_console.print("interrupted; run the same command again to resume", markup=False)
        raise KeyboardInterrupt
    if c["failed"]:
        raise BatchFailedError(
            f"{c['failed']} of {len(specs)} sequences failed (errors in {md_path}, "
            f"logs in {Path(out) / 'logs'}); run the same command again to retry them"
        )


def _run_live(todo, results, address, local_cpus, gpus_per_run, connect, run_jobs) -> None:
    """Run ``todo`` on Ray under a rich progress display; fills ``results`` by run name."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from sgtool.commands.common import console

    where = address or "local"
    with console.status(f"starting Ray ({where}) ..."):
        conn = connect(address, num_cpus=local_cpus)
    try:
        console.print(f"Ray: {where}, {conn.cpus:g} CPUs; {len(todo)} sequences to run")
        columns = [
            TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.fields[info]}"),
        ]  # fmt: skip
        with Progress(*columns, console=console) as bar:
            task = bar.add_task("batch", total=len(todo), info="")
            failed = 0
            running: dict[str, str] = {}

            def show() -> None:
                run = ", ".join(f"{n} ({p})" for n, p in sorted(running.items()))
                info = f"running {len(running)}" + (f": {run}" if run else "")
                if failed:
                    info += f"  [red]failed {failed}[/]"
                bar.update(task, info=info)

            def on_result(spec, res) -> None:
                nonlocal failed
                results[spec.name] = res
                running.pop(spec.name, None)
                failed += res.status == "failed"
                bar.advance(task)
                msg = f"{res.status:7s} {spec.name}  {res.wall_s:.1f} s"
                if res.steps:
                    msg += f"  ({', '.join(res.steps)})"
                if res.error:
                    msg += f"  {res.error}"
                bar.console.print(msg, markup=False, highlight=False, soft_wrap=True)
                show()

            def on_poll(phases: dict[str, str]) -> None:
                running.clear()
                running.update({n: p for n, p in phases.items() if n not in results})
                show()

            run_jobs(conn, todo, gpus_per_run=gpus_per_run, on_result=on_result, on_poll=on_poll)
    finally:
        conn.close()


def _print_table(results) -> None:
    from rich.table import Table

    from sgtool.batch.summary import METRIC_COLUMNS, aggregate, format_cells
    from sgtool.commands.common import console

    t = Table(title="sgtool batch")
    t.add_column("sequence")
    t.add_column("status")
    for _, _, header, _ in METRIC_COLUMNS:
        t.add_column(header, justify="right")

    style = {"failed": "red", "done": "green"}
    for r in results:
        t.add_row(r.name, f"[{style.get(r.status, 'dim')}]{r.status}[/]", *format_cells(r.metrics))
    for row, agg in aggregate(results).items():
        t.add_row(row, "", *format_cells(agg), style="bold")
    console.print(t)


def register(app: typer.Typer) -> None:
    app.command("batch")(batch)
