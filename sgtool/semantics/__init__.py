"""Semantic sources (what each pixel's 16-channel target and label are) and the classifier head."""

from sgtool.semantics.classifier import make_classifier
from sgtool.semantics.prototypes import class_prototypes
from sgtool.semantics.sources import GTSource, NetSource, NoSemantics, SemanticSource, make_source

__all__ = [
    "GTSource",
    "NetSource",
    "NoSemantics",
    "SemanticSource",
    "class_prototypes",
    "make_classifier",
    "make_source",
]
