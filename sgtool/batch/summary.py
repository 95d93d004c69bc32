"""The batch summary: ``DIR/summary.csv`` and ``DIR/summary.md``.

One row per sequence in the order given (status, frames, seconds, ATE RMSE, PSNR, depth L1,
mIoU, steps, error), then a ``mean`` and a ``median`` row over the sequences that have each
number (failed ones included when their run got that far). Empty cells mean "not measured".
"""

from __future__ import annotations

import csv
import io
import os
import statistics
from collections.abc import Sequence
from pathlib import Path

from sgtool.batch.job import JobResult

#: (metrics.json key, CSV column, Markdown header, Markdown format)
METRIC_COLUMNS = (
    ("frames", "frames", "frames", "{:.0f}"),
    ("seconds", "seconds", "seconds", "{:.1f}"),
    ("ate_rmse_cm", "ate_rmse_cm", "ATE RMSE [cm]", "{:.2f}"),
    ("psnr_db", "psnr_db", "PSNR [dB]", "{:.2f}"),
    ("depth_l1_cm", "depth_l1_cm", "depth L1 [cm]", "{:.2f}"),
    ("miou", "miou", "mIoU [%]", "{:.2f}"),
)
CSV_HEADER = ("name", "status", *(c[1] for c in METRIC_COLUMNS), "steps", "error")


def _number(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v)


def aggregate(results: Sequence[JobResult]) -> dict[str, dict[str, float | None]]:
    """``{"mean": {key: value}, "median": {...}}`` over the results that have each metric."""
    out: dict[str, dict[str, float | None]] = {"mean": {}, "median": {}}
    for key, *_ in METRIC_COLUMNS:
        vals = [x for r in results if (x := _number(r.metrics.get(key))) is not None]
        out["mean"][key] = statistics.fmean(vals) if vals else None
        out["median"][key] = statistics.median(vals) if vals else None
    return out


def counts(results: Sequence[JobResult]) -> dict[str, int]:
    """How many results have each status (done, skipped, failed)."""
    c = {"done": 0, "skipped": 0, "failed": 0}
    for r in results:
        c[r.status] = c.get(r.status, 0) + 1
    return c


def csv_text(results: Sequence[JobResult]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    for r in results:
        vals = [_number(r.metrics.get(k)) for k, *_ in METRIC_COLUMNS]
        w.writerow([r.name, r.status, *("" if v is None else f"{v:.6g}" for v in vals),
                    "; ".join(r.steps), r.error or ""])  # fmt: skip
    for row, agg in aggregate(results).items():
        vals = [agg[k] for k, *_ in METRIC_COLUMNS]
        w.writerow([row, "", *("" if v is None else f"{v:.6g}" for v in vals), "", ""])
    return buf.getvalue()


def format_cells(values: dict) -> list[str]:
    """The metric cells of one row, formatted for people ("" where a value is missing)."""
    out = []
    for key, _, _, fmt in METRIC_COLUMNS:
        v = _number(values.get(key))
        out.append("" if v is None else fmt.format(v))
    return out


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_text(results: Sequence[JobResult], title: str = "sgtool batch") -> str:
    c = counts(results)
    lines = [
        f"# {title}",
        "",
        f"{len(results)} sequences: {c['done']} done, {c['skipped']} skipped (already "
        f"finished), {c['failed']} failed.",
        "",
        "| sequence | status | " + " | ".join(h for _, _, h, _ in METRIC_COLUMNS) + " | error |",
        "|---|---|" + "---:|" * len(METRIC_COLUMNS) + "---|",
    ]

    for r in results:
        row = [_md_cell(r.name), r.status, *format_cells(r.metrics), _md_cell(r.error or "")]
        lines.append("| " + " | ".join(row) + " |")
    for row, agg in aggregate(results).items():
        lines.append(f"| **{row}** | | {' | '.join(format_cells(agg))} | |")
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    """Write through a temp file and a rename (readers never see half a summary)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_summary(out: Path, results: Sequence[JobResult]) -> tuple[Path, Path]:
    """Write ``out/summary.csv`` and ``out/summary.md`` (atomically); return both paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "summary.csv", out / "summary.md"
    _write_atomic(csv_path, csv_text(results))
    _write_atomic(md_path, markdown_text(results, title=f"sgtool batch: {out}"))
    return csv_path, md_path
