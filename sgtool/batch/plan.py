"""What a batch does: the sequences, their run names and one :class:`JobSpec` per sequence.

Layout of a batch folder ``DIR``::

    DIR/<name>/        one run folder per sequence (the `sgtool slam` contract)
    DIR/logs/<name>.log what that sequence's job printed, and the traceback of a failure
    DIR/summary.csv    one row per sequence, then mean and median rows
    DIR/summary.md     the same as a Markdown table
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from sgtool.errors import ConfigError

LOG_DIR = "logs"
#: names a run folder may not take (they are the batch's own files and folders)
RESERVED = frozenset({LOG_DIR, "summary.csv", "summary.md"})
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class JobSpec:
    """One sequence's work, as sent to a Ray worker (plain, picklable fields).

    Paths are as given on the command line; on a cluster every worker must see them.
    """

    name: str  # run name, unique in the batch
    seq: str  # sequence folder
    run_dir: str  # DIR/<name>
    log_path: str  # DIR/logs/<name>.log
    recipe: str | None = None  # None: the sequence's own default (as `sgtool slam`)
    overrides: tuple[str, ...] = ()  # --set key=value
    device: str = "auto"  # the root --device
    evaluate: bool = False  # run `sgtool eval` after slam
    exports: tuple[str, ...] = ()  # export formats after slam (ply, points, mesh, colmap)
    cpus: int = 1  # torch (and native renderer) threads


def read_list(path: Path) -> list[Path]:
    """Sequence folders listed one a line in ``path``; ``#`` starts a comment, blank lines are
    skipped. Relative entries are taken relative to the list file's folder."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--list {path}: no such file; write one sequence folder per line")
    seqs = []
    for line in path.read_text().splitlines():
        entry = line.split("#", 1)[0].strip()
        if entry:
            p = Path(entry).expanduser()
            seqs.append(p if p.is_absolute() else path.parent / p)
    if not seqs:
        raise ConfigError(f"--list {path}: lists no sequence folders")
    return seqs


def run_names(seqs: list[Path]) -> list[str]:
    """Run folder names from the sequence folder names, de-duplicated in order.

    ``a/office0``, ``b/office0`` -> ``office0``, ``office0-2``; unsafe characters become ``_``.
    """
    used: set[str] = set(RESERVED)
    names = []
    for seq in seqs:
        base = Path(seq).name or Path(seq).resolve().name or "seq"
        base = _UNSAFE.sub("_", base).strip("._") or "seq"
        name, k = base, 2
        while name in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        names.append(name)
    return names


def parse_exports(text: str | None) -> tuple[str, ...]:
    """``"mesh,ply"`` -> ``("mesh", "ply")``, checked against the export formats."""
    if not text:
        return ()
    from sgtool.export.from_run import FORMATS

    fmts = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    bad = [f for f in fmts if f not in FORMATS]
    if bad:
        raise ConfigError(
            f"--export: unknown format {bad[0]!r}; use a comma list of {', '.join(FORMATS)}"
        )
    return fmts


def make_specs(
    seqs: list[Path],
    out: Path,
    *,
    recipe: str | None = None,
    overrides: tuple[str, ...] = (),
    device: str = "auto",
    evaluate: bool = False,
    exports: tuple[str, ...] = (),
    cpus: int = 1,
) -> list[JobSpec]:
    """One :class:`JobSpec` per sequence, with run folders ``out/<name>``."""
    if not seqs:
        raise ConfigError("no sequences: pass sequence folders or --list FILE")
    if cpus < 1:
        raise ConfigError(f"--cpus-per-run must be >= 1, got {cpus}")
    out = Path(out)
    return [
        JobSpec(
            name=name,
            seq=str(seq),
            run_dir=str(out / name),
            log_path=str(out / LOG_DIR / f"{name}.log"),
            recipe=recipe,
            overrides=tuple(overrides),
            device=device,
            evaluate=evaluate,
            exports=tuple(exports),
            cpus=cpus,
        )
        for seq, name in zip(seqs, run_names(seqs), strict=True)
    ]
