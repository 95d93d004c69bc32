"""Class prototypes, feature targets and the classifier head."""

from __future__ import annotations

import pytest
import torch

from sgtool.errors import ConfigError
from sgtool.semantics import class_prototypes, make_classifier, make_source
from sgtool.semantics.prototypes import feature_targets


def test_prototypes_orthonormal_and_seeded():
    p = class_prototypes(13, 16, seed=0)
    assert p.shape == (13, 16)
    torch.testing.assert_close(p @ p.T, torch.eye(13), atol=1e-5, rtol=0)
    assert torch.equal(p, class_prototypes(13, 16, seed=0))
    assert not torch.allclose(p, class_prototypes(13, 16, seed=1))
    many = class_prototypes(40, 16, seed=0)
    torch.testing.assert_close(many.norm(dim=1), torch.ones(40))
    off = (many @ many.T - torch.eye(40)).abs()
    assert float(off.max()) < 0.95


def test_feature_targets_and_classifier_argmax():
    p = class_prototypes(5, 16, seed=2)
    labels = torch.tensor([[0, 4], [-1, 2]])
    t = feature_targets(labels, p)
    torch.testing.assert_close(t[0, 1], p[4])
    assert float(t[1, 0].abs().sum()) == 0.0
    head = make_classifier(p, init_scale=10.0)
    pred = head(t).argmax(-1)
    assert pred[0, 0] == 0 and pred[0, 1] == 4 and pred[1, 1] == 2


def test_make_source():
    src = make_source("gt", ["a", "b"], 16, seed=0)
    labels, feat = src.targets(torch.tensor([[1]]), (1, 1))
    assert src.enabled and src.num_classes == 2 and feat.shape == (1, 1, 16)
    none = make_source("none", None, 16, seed=0)
    lab, feat = none.targets(None, (2, 3))
    assert not none.enabled and lab is None and float(feat.abs().sum()) == 0.0
    with pytest.raises(ConfigError, match="no semantic labels"):
        make_source("gt", None, 16, seed=0, sequence_path="seq")
    with pytest.raises(ConfigError, match="unknown semantics"):
        make_source("segnet", ["a"], 16, seed=0)
