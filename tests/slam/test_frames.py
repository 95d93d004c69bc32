"""SLAM's frame path: the sequence opened at the SLAM resolution, a mismatch named."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.config import load_config
from sgtool.errors import ConfigError
from sgtool.slam.frames import check_opened, open_slam_sequence, prepare_frame


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    return write_scene(
        tmp_path_factory.mktemp("fr") / "s", SynthConfig(frames=5, width=64, height=48, seed=4)
    )


def test_open_slam_sequence_selects_resizes_and_crops(scene):
    from sgtool.data import open_sequence

    cfg = load_config(None, ["data.downscale=0.5", "data.crop=2", "data.start=1", "data.stride=2"])
    seq = open_slam_sequence(scene, None, cfg.data)
    full = open_sequence(scene)
    assert len(seq) == 2 and (seq.camera.width, seq.camera.height) == (28, 20)
    check_opened(seq, cfg.data)  # no error
    f = prepare_frame(seq[1], 1, "cpu", depth_max_m=1.5)
    assert tuple(f.rgb.shape) == (20, 28, 3) and f.labels.shape == f.depth.shape
    # frame 1 is raw frame 1 + 1 * 2 = 3; its labels are full-resolution pixels (2u+1, 2v+1)
    np.testing.assert_array_equal(f.labels.numpy(), full[3].labels[1::2, 1::2][2:-2, 2:-2])
    np.testing.assert_allclose(f.gt_c2w, full[3].c2w)
    assert f.depth.max() <= 1.5 and (seq[1].depth_m > 1.5).any()  # the cut happened here


def test_a_sequence_opened_otherwise_is_a_config_error(scene):
    from sgtool.data import open_sequence
    from sgtool.slam.pipeline import SlamPipeline

    cfg = load_config(None, ["device=cpu", "data.downscale=0.5"])
    with pytest.raises(ConfigError, match=r"downscale=1.0 \(config 0.5\).*open_slam_sequence"):
        SlamPipeline(cfg, open_sequence(scene))
