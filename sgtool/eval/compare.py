"""`sgtool compare` as a library call: a run's (or a mesh file's) reconstruction vs a GT mesh."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class Comparison:
    """What :func:`compare_reconstruction` measured and wrote.

    Attributes:
        metrics: the content of ``out_dir/compare.json`` (docs/outputs.md).
        pred: the predicted mesh compared (the run's extracted mesh, or the file given).
        gt: the ground-truth mesh.
        out_dir: where compare.json and the heat maps are.
        views: the run's frame count (None for a mesh file).
    """

    metrics: dict[str, Any]
    pred: Path
    gt: Path
    out_dir: Path
    views: int | None = None


def check_options(samples: int, threshold: float, align: str) -> None:
    """ConfigError for a bad ``--samples``, ``--threshold`` or ``--align``."""
    from sgtool.errors import ConfigError
    from sgtool.eval.alignment import ALIGN_MODES

    if samples < 1:
        raise ConfigError(f"--samples must be >= 1, got {samples}")
    if not threshold > 0:
        raise ConfigError(f"--threshold must be > 0 metres, got {threshold}")
    if align not in ALIGN_MODES:
        raise ConfigError(f"unknown --align {align!r}; use one of {', '.join(ALIGN_MODES)}")


def compare_reconstruction(
    source: Path,
    gt: Path,
    *,
    samples: int = 200_000,
    threshold: float = 0.05,
    seed: int = 0,
    out: Path | None = None,
    align: str = "first",
    voxel_size: float = 0.02,
    trunc: float | None = None,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    on_extract: Callable[[Path], None] | None = None,
) -> Comparison:
    """Accuracy, completion, F-score (and per-class IoU) of ``source`` against ``gt``.

    Args:
        source: a run folder (its mesh is extracted first when missing or stale; it is moved
            into the GT frame by ``align``, :func:`sgtool.eval.alignment.run_alignment`) or a
            predicted mesh (.ply).
        gt: the ground-truth mesh (.ply).
        samples, threshold, seed: points sampled per surface, the precision/recall distance
            in metres, the sampling seed.
        out: folder for compare.json and heat maps (default RUN/compare or beside the mesh).
        voxel_size, trunc, backend, device, progress: the mesh extraction of a run;
            ``on_extract(run_dir)`` is called before it starts.
    """
    from sgtool.errors import RunFolderError
    from sgtool.eval.alignment import run_alignment
    from sgtool.eval.reconstruction import write_comparison
    from sgtool.export.from_run import ensure_run_mesh
    from sgtool.export.meshio import read_mesh

    check_options(samples, threshold, align)
    source, gt = Path(source), Path(gt)
    gt_mesh = read_mesh(gt, what="GT mesh")
    info: dict = {"gt": str(gt)}
    gt_seen = None
    views = None
    if source.is_dir() or (not source.exists() and source.suffix == ""):
        run_dir = source
        if not run_dir.is_dir():
            raise RunFolderError(
                f"{run_dir}: no such run folder; pass the --out folder of `sgtool slam` or a mesh"
            )
        if not (run_dir / "checkpoint.pt").is_file():
            raise RunFolderError(
                f"{run_dir / 'checkpoint.pt'}: missing; run `sgtool slam ... --out {run_dir}` first"
            )
        mesh_path = ensure_run_mesh(
            run_dir, voxel_size=voxel_size, trunc=trunc, backend=backend, device=device,
            progress=progress, on_extract=on_extract,
        )  # fmt: skip
        pred = read_mesh(mesh_path, what="predicted mesh")
        info["run"] = str(run_dir)
        from sgtool.run_folder import load_run

        run = load_run(run_dir)
        T = run_alignment(run_dir, run.c2w, align)  # noqa: N806
        if T is not None:
            pred = pred.transformed(T)
        poses = run.c2w if T is None else T @ run.c2w
        views = len(poses)

        def gt_seen(points, views=poses, camera=run.camera):
            from sgtool.eval.visibility import seen_mask

            return seen_mask(points, gt_mesh, camera, views)

        info["align"] = align
        info["alignment"] = None if T is None else T.tolist()
        out_dir = Path(out) if out else run_dir / "compare"
    else:
        mesh_path = source
        pred = read_mesh(source, what="predicted mesh")
        out_dir = Path(out) if out else source.parent / "compare"
    info["pred"] = str(mesh_path)
    m = write_comparison(
        out_dir, pred, gt_mesh, samples=samples, threshold=threshold, seed=seed, info=info,
        gt_seen=gt_seen,
    )  # fmt: skip
    return Comparison(m, mesh_path, gt, out_dir, views)
