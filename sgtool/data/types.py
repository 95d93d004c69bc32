"""The shared data structures every dataset loader returns."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgtool.geometry.camera import Camera

#: Label id of pixels without a class (void / unlabelled). Never a real class index.
IGNORE_LABEL = -1


@dataclass
class Frame:
    """One RGB-D frame, always on the CPU as numpy arrays.

    Attributes:
        index: position of the frame in its (range/stride-selected) sequence.
        timestamp: seconds (dataset time; frame index / fps where the format has none).
        rgb: [H, W, 3] float32 in [0, 1].
        depth_m: [H, W] float32 metres, 0 = invalid.
        c2w: [4, 4] float64 camera-to-world ground-truth pose, or None.
        labels: [H, W] int64 class ids, ``IGNORE_LABEL`` (-1) for void, or None.
        source_index: the frame's index in the original dataset (before start/stride), or None.
        eval_labels: [H, W] int64 exact labels where ``labels`` are noisy supervision (e.g.
            ``sgtool synth --label-noise``); metrics score against these. None: ``labels``
            are the truth.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth_m: np.ndarray
    c2w: np.ndarray | None = None
    labels: np.ndarray | None = None
    source_index: int | None = None
    eval_labels: np.ndarray | None = None


@dataclass
class ClassInfo:
    """Semantic classes of a sequence: names and display colours (uint8 RGB)."""

    names: list[str]
    colors: list[tuple[int, int, int]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.names)


class Sequence(ABC):
    """An RGB-D sequence with lazy frame loading.

    Subclasses implement ``__len__`` and ``load(i)``; ``__getitem__`` checks the index.
    """

    #: short format name, e.g. "replica", "tum"
    format_name: str = ""
    #: the selection and resize the frames were opened with (:func:`sgtool.data.open_sequence`):
    #: frame i is raw frame ``start + i * stride``, images ``downscale`` x the raw size, then
    #: ``crop`` pixels removed from every border; a sequence built in memory has the identity
    start: int = 0
    stride: int = 1
    downscale: float = 1.0
    crop: int = 0

    def __init__(self, path: Path, camera: Camera, name: str | None = None):
        self.path = Path(path)
        self.camera = camera
        self.name = name or self.path.name
        self.classes: ClassInfo | None = None
        self.mesh_path: Path | None = None
        self.warnings: list[str] = []

    @property
    def class_names(self) -> list[str] | None:
        return self.classes.names if self.classes else None

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def load(self, i: int) -> Frame:
        """Load frame ``i`` (0 <= i < len)."""

    @property
    def has_poses(self) -> bool:
        return False

    @property
    def has_labels(self) -> bool:
        return False

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        return self.load(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]
