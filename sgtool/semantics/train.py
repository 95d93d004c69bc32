"""Training and running the 2D segmenters of :mod:`sgtool.semantics.models`.

:func:`train_segmenter` fits a model on labelled RGB-D sequences (any loader format): every
``val_every``-th frame is held out for validation, the cross-entropy is class-frequency
weighted (``w_c ~ freq_c^-power``, normalised to mean 1 over the classes seen, so rare classes
such as lamp or rug are not drowned by wall and floor), and the 2D mIoU on the held-out frames
is reported per epoch. Held-out frames neighbour training frames, so their mIoU says how well
the model fits those rooms, not how it does on a new one: ``val_sequences`` validates on whole
other sequences instead (``train-seg --val SEQ``). With ``dinov2-head`` the backbone is frozen
and its feature grids are computed once per frame, so only the head trains.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from sgtool.data.types import IGNORE_LABEL, Frame, Sequence
from sgtool.errors import DataError
from sgtool.metrics.semantic import ConfusionMatrix
from sgtool.semantics.models.heads import DinoV2Head, SegModel, build_model, valid_pixel_norms

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Hyper-parameters of ``sgtool train-seg``."""

    arch: str = "cnn"  # cnn | dinov2-head
    epochs: int = 15
    batch_size: int = 8
    lr: float = 2e-3  # Adam
    weight_decay: float = 1e-4
    val_every: int = 10  # every val_every-th frame of each sequence is held out (0 = none)
    class_weight_power: float = 0.5  # w_c ~ freq_c^-power; 0 = unweighted
    seed: int = 0
    backbone: str = "vits14"  # dinov2-head only: vits14 | vitb14
    input_height: int = 224  # dinov2-head only: backbone input height (multiple of 14)
    augment: bool = True  # cnn only: random flips and colour changes (see augment_batch)


@dataclass
class EpochStats:
    epoch: int
    train_loss: float
    val_miou: float | None  # percent, None without validation frames
    seconds: float


@dataclass
class TrainReport:
    arch: str
    class_names: list[str]
    train_frames: int
    val_frames: int
    resolution: tuple[int, int]  # (width, height)
    epochs: list[EpochStats] = field(default_factory=list)
    class_weights: list[float] = field(default_factory=list)
    seconds: float = 0.0
    config: dict = field(default_factory=dict)
    val_sequences: list[str] = field(default_factory=list)  # empty: held-out frames
    embedding_norm: float | None = None  # median per-pixel |embedding| (see embedding_norm)

    @property
    def final_val_miou(self) -> float | None:
        return self.epochs[-1].val_miou if self.epochs else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["final_val_miou"] = self.final_val_miou
        return d


def frame_tensors(frame: Frame) -> tuple[Tensor, Tensor]:
    """A frame as model input: rgb [1, 3, H, W] in [0, 1], depth [1, 1, H, W] metres."""
    rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None].float()
    depth = torch.from_numpy(np.ascontiguousarray(frame.depth_m))[None, None].float()
    return rgb, depth


def labelled_frames(sequences: list[Sequence]) -> tuple[list[Frame], list[str]]:
    """Every frame of every sequence; all must carry labels with the same class names."""
    names: list[str] | None = None
    frames: list[Frame] = []
    for seq in sequences:
        if not seq.has_labels or not seq.class_names:
            raise DataError(f"{seq.path} has no semantic labels; train-seg needs labelled frames")
        if names is None:
            names = list(seq.class_names)
        elif list(seq.class_names) != names:
            raise DataError(
                f"{seq.path} has classes {seq.class_names}, the first sequence {names}; "
                "train on sequences with one class list"
            )
        frames.extend(seq[i] for i in range(len(seq)))
    if not frames or names is None:
        raise DataError("no frames to train on; check the sequences' frame ranges")
    shapes = {f.rgb.shape[:2] for f in frames}
    if len(shapes) > 1:
        raise DataError(f"frames have different sizes {sorted(shapes)}; use one --downscale")
    return frames, names


def class_weights(labels: list[np.ndarray], num_classes: int, power: float) -> Tensor:
    """[C] cross-entropy weights ~ freq^-power, mean 1 over the classes present; 0 if absent."""
    counts = np.zeros(num_classes, dtype=np.float64)
    for lab in labels:
        valid = lab[lab >= 0]
        counts += np.bincount(valid.ravel(), minlength=num_classes)[:num_classes]
    present = counts > 0
    w = np.zeros(num_classes)
    w[present] = (counts[present] / counts[present].sum()) ** (-power)
    w[present] /= w[present].mean()
    return torch.from_numpy(w).float()


def split(frames: list[Frame], val_every: int) -> tuple[list[Frame], list[Frame]]:
    """(train, validation): every ``val_every``-th frame (by index) is held out."""
    if val_every <= 0:
        return frames, []
    val = [f for f in frames if f.index % val_every == val_every // 2]
    train = [f for f in frames if f.index % val_every != val_every // 2]
    return (train or val), val


@torch.no_grad()
def predict(model: SegModel, frame: Frame) -> tuple[np.ndarray, Tensor]:
    """(labels [H, W] int64, embedding [H, W, E] float32) of one frame (model in eval mode)."""
    rgb, depth = frame_tensors(frame)
    emb, logits = model(rgb, depth)
    return logits[0].argmax(0).numpy().astype(np.int64), emb[0].permute(1, 2, 0).contiguous()


def evaluate(model: SegModel, frames: list[Frame], num_classes: int) -> ConfusionMatrix:
    """Confusion matrix of the model's argmax labels against the frames' labels."""
    was_training = model.training
    model.eval()
    cm = ConfusionMatrix(num_classes, ignore_index=IGNORE_LABEL)
    for f in frames:
        if f.labels is not None:
            cm.update(predict(model, f)[0], f.labels)
    model.train(was_training)
    return cm


def train_segmenter(
    sequences: list[Sequence],
    cfg: TrainConfig,
    backbone_weights: Path | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    on_epoch: Callable[[EpochStats], None] | None = None,
    val_sequences: list[Sequence] | None = None,
) -> tuple[SegModel, TrainReport]:
    """Train ``cfg.arch`` on the sequences; returns the model (eval mode) and its report.

    With ``val_sequences`` every frame of ``sequences`` trains and the validation mIoU is over
    every frame of ``val_sequences`` (same class list); else every ``cfg.val_every``-th frame
    is held out.

    ``progress(done_steps, total_steps, info)`` is called after every optimiser step and
    ``on_epoch(stats)`` after every epoch (loss, validation mIoU, seconds).
    """
    from sgtool.semantics.models.model_file import load_backbone_weights

    started = time.perf_counter()
    torch.manual_seed(cfg.seed)
    frames, names = labelled_frames(list(sequences) + list(val_sequences or []))
    if val_sequences:  # one class list and frame size for both (labelled_frames checks)
        n_train = sum(len(seq) for seq in sequences)
        train, val = frames[:n_train], frames[n_train:]
    else:
        train, val = split(frames, cfg.val_every)
    num_classes = len(names)
    config = {"size": cfg.backbone, "input_height": cfg.input_height}
    model = build_model(cfg.arch, num_classes, config if cfg.arch == "dinov2-head" else None)
    if isinstance(model, DinoV2Head):
        if backbone_weights is None:
            log.warning("no --backbone-weights: the DINOv2 backbone keeps its random weights")
        else:
            load_backbone_weights(model, backbone_weights)
    weights = class_weights([f.labels for f in train], num_classes, cfg.class_weight_power)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    inputs = _training_inputs(model, train)
    labels = torch.stack([torch.from_numpy(f.labels) for f in train])
    h, w = labels.shape[-2:]
    report = TrainReport(
        cfg.arch, names, len(train), len(val), (int(w), int(h)),
        class_weights=[round(float(x), 4) for x in weights], config=asdict(cfg),
        val_sequences=[str(v.path) for v in val_sequences or []],
    )  # fmt: skip
    steps_per_epoch = -(-len(train) // cfg.batch_size)
    total, done = cfg.epochs * steps_per_epoch, 0
    gen = torch.Generator().manual_seed(cfg.seed)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(total, 1))
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        if isinstance(model, DinoV2Head):
            model.backbone.eval()
        order = torch.randperm(len(train), generator=gen)
        losses = []
        for start in range(0, len(train), cfg.batch_size):
            idx = order[start : start + cfg.batch_size]
            batch = {k: v[idx] for k, v in inputs.items()}
            target = labels[idx]
            if cfg.augment and "grid" not in batch:
                batch["rgb"], batch["depth"], target = augment_batch(
                    batch["rgb"], batch["depth"], target, gen
                )
            logits = _logits(model, batch, (h, w))
            loss = F.cross_entropy(logits, target, weight=weights, ignore_index=IGNORE_LABEL)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            done += 1
            if progress is not None:
                progress(done, total, f"epoch {epoch + 1}/{cfg.epochs} loss {losses[-1]:.3f}")
        val_miou = evaluate(model, val, num_classes).miou() if val else None
        stats = EpochStats(epoch + 1, float(np.mean(losses)), val_miou, time.perf_counter() - t0)
        report.epochs.append(stats)
        if on_epoch is not None:
            on_epoch(stats)
        log.info("epoch %d: loss %.4f val mIoU %s", epoch + 1, np.mean(losses), val_miou)
    report.embedding_norm = embedding_norm(model, val or train[:: max(1, len(train) // 32)])
    report.seconds = time.perf_counter() - started
    return model.eval(), report


@torch.no_grad()
def embedding_norm(model: SegModel, frames: list[Frame]) -> float:
    """Median over the valid-depth pixels of ``frames`` of the L2 norm of the model's
    embedding. ``--semantics net`` divides feature targets by it, so a map's embeddings are
    about unit length, like the ``gt`` prototypes, whatever scale training gave the model."""
    was_training = model.training
    model.eval()
    norms = []
    for f in frames:
        rgb, depth = frame_tensors(f)
        norms.append(valid_pixel_norms(model(rgb, depth)[0][0], depth[0, 0]))
    model.train(was_training)
    return float(torch.cat(norms).median()) if norms else 1.0


def _training_inputs(model: SegModel, frames: list[Frame]) -> dict[str, Tensor]:
    """Stacked inputs; for dinov2-head the frozen backbone's grids, computed once."""
    rgb = torch.cat([frame_tensors(f)[0] for f in frames])
    depth = torch.cat([frame_tensors(f)[1] for f in frames])
    if isinstance(model, DinoV2Head):
        model.backbone.eval()
        with torch.no_grad():
            grids = torch.cat([model.backbone_grid(rgb[i : i + 4]) for i in range(0, len(rgb), 4)])
        return {"grid": grids}
    return {"rgb": rgb, "depth": depth}


def augment_batch(
    rgb: Tensor, depth: Tensor, labels: Tensor, gen: torch.Generator
) -> tuple[Tensor, Tensor, Tensor]:
    """Random training views of a batch, per frame: a left-right flip (p = 0.5), the colour
    channels permuted, and each channel scaled by a gain in [0.6, 1.4] (then clipped to
    [0, 1]). Colours of a class differ between rooms, so the model must not lean on them;
    depth is only flipped. Shapes: rgb [B, 3, H, W], depth [B, 1, H, W], labels [B, H, W].
    """
    b = rgb.shape[0]
    flip = torch.rand(b, generator=gen) < 0.5
    rgb, depth, labels = rgb.clone(), depth.clone(), labels.clone()
    rgb[flip] = rgb[flip].flip(-1)
    depth[flip] = depth[flip].flip(-1)
    labels[flip] = labels[flip].flip(-1)
    perm = torch.stack([torch.randperm(3, generator=gen) for _ in range(b)])  # [B, 3]
    rgb = torch.gather(rgb, 1, perm[:, :, None, None].expand_as(rgb))
    gain = 0.6 + 0.8 * torch.rand(b, 3, 1, 1, generator=gen)
    return (rgb * gain).clamp(0.0, 1.0), depth, labels


def _logits(model: SegModel, batch: dict[str, Tensor], size: tuple[int, int]) -> Tensor:
    if "grid" in batch:
        head = model.segmentation_conv  # type: ignore[attr-defined]
        emb = head[1](head[0](batch["grid"]))
        emb = F.interpolate(emb, size=size, mode="bilinear", align_corners=False)
        return model.classifier(emb)
    return model(batch["rgb"], batch["depth"])[1]
