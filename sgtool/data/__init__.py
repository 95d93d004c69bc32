"""Dataset layer: one module per input format, all yielding the same Frame / Sequence."""

from sgtool.data.types import IGNORE_LABEL, ClassInfo, Frame, Sequence
from sgtool.geometry.camera import Camera

__all__ = ["IGNORE_LABEL", "Camera", "ClassInfo", "Frame", "Sequence"]
