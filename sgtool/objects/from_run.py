"""``sgtool objects`` on a run folder: extract the instances, write objects.json + PLYs.

Outputs::

    RUN/objects.json            the instances (schema: sgtool.objects.schema)
    RUN/objects/NNN_<class>.ply one coloured point cloud per instance (Gaussian centres)
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np

from sgtool.errors import RunFolderError
from sgtool.objects.instances import ExtractOptions, extract_instances
from sgtool.objects.schema import OBJECTS_JSON, ObjectInstance, objects_document
from sgtool.run_folder import Run, write_json

OBJECTS_DIR = "objects"


def require_semantics(run: Run) -> list[str]:
    """The run's class names; a run made without semantics is a user error."""
    if run.classifier is None:
        raise RunFolderError(
            f"{run.path}: this run has no semantics (no classifier in its checkpoint); "
            "re-run `sgtool slam` with --semantics gt on a sequence with labels"
        )
    n = int(run.classifier.out_features)
    names = list(run.class_names or [])
    return names + [f"class_{i}" for i in range(len(names), n)]


def gaussian_probs(run: Run) -> np.ndarray:
    """[N, C] classifier softmax of every Gaussian of the run."""
    import torch

    with torch.no_grad():
        logits = run.classifier(run.map.embeddings.float())
        return torch.softmax(logits, dim=-1).cpu().numpy().astype(np.float64)


def objects_from_run(
    run: Run, options: ExtractOptions | None = None, *, backend: str = "auto", device: str = "cpu"
) -> list[ObjectInstance]:
    """The object instances of a loaded run (see :mod:`sgtool.objects.instances`)."""
    from sgtool.objects.surface import surface_positions
    from sgtool.objects.views import render_views

    options = options or ExtractOptions()
    options.check()
    names = require_semantics(run)
    m = run.map
    views = None
    if len(m) and (options.surface or options.join_gaps):
        views = render_views(run, max_views=options.max_views, backend=backend, device=device)
    if options.surface and len(m):
        sp = surface_positions(run, views=views)
        points, pad = sp.points, sp.pad
    else:
        points, pad = m.means.detach().cpu().numpy(), m.radii.detach().cpu().numpy()
    return extract_instances(
        points,
        pad,
        m.opacity.detach().cpu().numpy(),
        gaussian_probs(run),
        names,
        options,
        views=views,
    )


def ply_name(obj: ObjectInstance) -> str:
    safe = re.sub(r"[^A-Za-z0-9_-]+", "-", obj.class_name).strip("-") or "object"
    return f"{obj.id:03d}_{safe}.ply"


def write_objects(run: Run, objects: list[ObjectInstance], options: ExtractOptions) -> list[Path]:
    """Write RUN/objects.json and RUN/objects/*.ply (the folder replaced as a whole)."""
    from plyfile import PlyElement

    from sgtool.export.common import replace_dir_atomic, write_ply_atomic
    from sgtool.export.points import rgb_to_uint8

    names = require_semantics(run)
    means = run.map.means.detach().cpu().numpy()
    rgb = rgb_to_uint8(run.map.rgb.detach().cpu().numpy())
    tmp = Path(tempfile.mkdtemp(prefix=f".{OBJECTS_DIR}.", dir=run.path))
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(c, "u1") for c in ("red", "green", "blue")]
    for obj in objects:
        idx = obj.members if obj.members is not None else np.zeros(0, dtype=np.int64)
        v = np.empty(len(idx), dtype=dt)
        v["x"], v["y"], v["z"] = means[idx].T
        v["red"], v["green"], v["blue"] = rgb[idx].T
        comment = [f"sgtool object {obj.id} {obj.class_name}"]
        write_ply_atomic(tmp / ply_name(obj), [PlyElement.describe(v, "vertex")], comment)
    replace_dir_atomic(tmp, run.path / OBJECTS_DIR)
    doc = objects_document(
        objects,
        source="run",
        class_names=names,
        structure_classes=list(options.structure),
        params=options.to_dict(),
    )
    write_json(run.path / OBJECTS_JSON, doc)
    return [run.path / OBJECTS_JSON, run.path / OBJECTS_DIR]
