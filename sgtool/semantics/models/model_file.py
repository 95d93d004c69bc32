"""The segmentation model file: one ``torch.save`` dict, and strict, explained loading.

Layout (``format = "sgtool-seg"``, ``version = 1``)::

    {"format": "sgtool-seg", "version": 1,
     "arch": "cnn" | "dinov2-head",
     "num_classes": C, "class_names": [C names],
     "config": {constructor arguments},
     "state_dict": {...},          # dinov2-head: the head only; the backbone comes from
                                   # --backbone-weights (an official DINOv2 .pth)
     "report": {...}}              # optional: training summary

Two foreign files load too: an official DINOv2 backbone (``dinov2_vits14_pretrain.pth`` or
``dinov2_vitb14_pretrain.pth``, 175 tensors) as ``backbone_weights``, and the SemGauss-SLAM
authors' segmentation checkpoint (``backbone.*`` + ``segmentation_conv.{1,3}``, 179 tensors,
its backbone fine-tuned) as the model file itself, which switches on ``authors_layout``.

Every problem is one :class:`~sgtool.errors.DataError` line naming the file and the first
missing / unexpected key or shape. Files are read with ``weights_only=True`` (no pickled code).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from sgtool.errors import DataError
from sgtool.files import atomic_write_bytes, make_dirs
from sgtool.semantics.models.heads import DinoV2Head, SegModel, build_model
from sgtool.semantics.models.vit import SPECS

FORMAT = "sgtool-seg"
VERSION = 1


def _read(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file; give the path of a model or weight file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle errors, foreign formats
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(
            f"{path} is not a readable torch file (truncated or corrupt?): {reason[:160]}; "
            "copy or re-save it"
        ) from exc


def check_state_dict(path: Path, module: nn.Module, state: dict[str, Tensor], what: str) -> None:
    """Raise one DataError line unless ``state`` has exactly ``module``'s keys and shapes."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]

    def more(items: list) -> str:
        return f" (and {len(items) - 1} more)" if len(items) > 1 else ""

    if missing:
        raise DataError(f"{path}: missing key {missing[0]!r}{more(missing)} for {what}")
    if unexpected:
        raise DataError(f"{path}: unexpected key {unexpected[0]!r}{more(unexpected)} for {what}")
    for k, v in expected.items():
        got = state[k]
        if not isinstance(got, Tensor) or tuple(got.shape) != tuple(v.shape):
            shape = tuple(got.shape) if isinstance(got, Tensor) else type(got).__name__
            raise DataError(
                f"{path}: {k!r} has shape {shape}, expected {tuple(v.shape)} for {what}"
            )


def _unwrap(obj: Any) -> Any:
    """Checkpoints are often ``{"model": sd}`` or ``{"state_dict": sd}`` around the tensors."""
    if isinstance(obj, dict) and "arch" not in obj:
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), dict):
                return obj[key]
    return obj


def dinov2_size_of(state: dict[str, Tensor], prefix: str = "") -> str | None:
    """``vits14`` / ``vitb14`` from a state dict's patch embedding width, else None."""
    w = state.get(prefix + "patch_embed.proj.weight")
    if not isinstance(w, Tensor) or w.ndim != 4:
        return None
    return next((name for name, s in SPECS.items() if s.embed_dim == w.shape[0]), None)


def load_backbone_weights(model: DinoV2Head, path: Path) -> None:
    """Load an official DINOv2 ``*_pretrain.pth`` into ``model.backbone`` (strict)."""
    path = Path(path)
    state = _unwrap(_read(path))
    if not isinstance(state, dict):
        raise DataError(f"{path} holds a {type(state).__name__}, not a DINOv2 state_dict")
    size = dinov2_size_of(state)
    if size is not None and size != model.size:
        raise DataError(f"{path} is a DINOv2 {size} backbone, but the model needs {model.size}")
    check_state_dict(path, model.backbone, state, f"a DINOv2 {model.size} backbone")
    model.backbone.load_state_dict(state, strict=True)


def _is_authors_checkpoint(obj: Any) -> bool:
    return (
        isinstance(obj, dict)
        and "segmentation_conv.1.weight" in obj
        and any(str(k).startswith("backbone.") for k in obj)
    )


def load_model(
    path: Path, backbone_weights: Path | None = None, class_names: list[str] | None = None
) -> tuple[SegModel, list[str], dict]:
    """Read a model file (or the authors' checkpoint) -> (model in eval mode, class names, meta).

    Args:
        path: the model file.
        backbone_weights: an official DINOv2 ``.pth``; required for ``dinov2-head`` files,
            which store only the head.
        class_names: names for the authors' checkpoint, which carries none (default
            ``class_0 ...``).
    """
    path = Path(path)
    obj = _unwrap(_read(path))
    if _is_authors_checkpoint(obj):
        model, names = _authors_model(path, obj, class_names)
        return model.eval(), names, {"arch": "semgauss-authors", "path": str(path)}
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise DataError(
            f"{path} is not an sgtool segmentation model (no format={FORMAT!r}); "
            "make one with `sgtool train-seg`"
        )
    if int(obj.get("version", 0)) > VERSION:
        raise DataError(f"{path} is model file version {obj['version']}; upgrade sgtool")
    for key in ("arch", "num_classes", "class_names", "state_dict"):
        if key not in obj:
            raise DataError(f"{path}: model file has no {key!r} entry")
    names = [str(n) for n in obj["class_names"]]
    if len(names) != int(obj["num_classes"]):
        raise DataError(f"{path}: {len(names)} class names for num_classes={obj['num_classes']}")
    try:
        model = build_model(obj["arch"], int(obj["num_classes"]), obj.get("config"))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: {exc}") from exc
    state = obj["state_dict"]
    if isinstance(model, DinoV2Head):
        if backbone_weights is None:
            raise DataError(
                f"{path} is a dinov2-head model; give the DINOv2 {model.size} backbone with "
                "--backbone-weights FILE (e.g. dinov2_vits14_pretrain.pth)"
            )
        load_backbone_weights(model, backbone_weights)
        head = nn.ModuleDict({"segmentation_conv": model.segmentation_conv})
        check_state_dict(path, head, state, "a dinov2-head head")
        head.load_state_dict(state, strict=True)
    else:
        check_state_dict(path, model, state, f"a {obj['arch']} model")
        model.load_state_dict(state, strict=True)
    meta = {k: v for k, v in obj.items() if k != "state_dict"}
    return model.eval(), names, meta


def _authors_model(
    path: Path, state: dict[str, Tensor], class_names: list[str] | None
) -> tuple[DinoV2Head, list[str]]:
    size = dinov2_size_of(state, "backbone.")
    if size is None:
        raise DataError(f"{path}: no recognisable backbone.patch_embed.proj.weight")
    w = state["segmentation_conv.3.weight"]
    num_classes, embed_dim = int(w.shape[0]), int(w.shape[1])
    model = DinoV2Head(num_classes, size=size, embed_dim=embed_dim, authors_layout=True)
    check_state_dict(path, model, state, f"the SemGauss-SLAM {size} segmentation checkpoint")
    model.load_state_dict(state, strict=True)
    names = list(class_names) if class_names else [f"class_{i}" for i in range(num_classes)]
    if len(names) != num_classes:
        raise DataError(f"{path} has {num_classes} classes, {len(names)} names were given")
    return model, names


def save_model(
    path: Path, model: SegModel, class_names: list[str], report: dict | None = None,
    embedding_norm: float | None = None,
) -> Path:  # fmt: skip
    """Write ``model`` atomically (temp file + rename) in the sgtool-seg layout;
    ``embedding_norm`` (the median per-pixel embedding norm) scales ``--semantics net``'s
    feature targets (absent: measured on a run's first frame)."""
    path = Path(path)
    if len(class_names) != model.num_classes:
        raise ValueError(f"{len(class_names)} class names for {model.num_classes} classes")
    state = model.head_state_dict() if isinstance(model, DinoV2Head) else model.state_dict()
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "arch": model.arch,
        "num_classes": model.num_classes,
        "class_names": list(class_names),
        "config": model.config(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in state.items()},
        "report": dict(report or {}),
    }
    if embedding_norm:
        payload["embedding_norm"] = float(embedding_norm)
    buf = io.BytesIO()
    torch.save(payload, buf)
    make_dirs(path.parent)
    atomic_write_bytes(path, buf.getvalue())
    return path
