"""Fixtures for the eval tests: a tiny synthetic scene and a fake run built from its GT frames.

The fake run stands in for `sgtool slam` output: its map is back-projected from ground-truth
frames at (perturbed) poses expressed in a different world frame than the ground truth, so
alignment, rendering and the metric bookkeeping are all exercised.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

SCENE_W, SCENE_H, SCENE_FRAMES, SCENE_NOVEL = 64, 48, 10, 2

#: a rigid change of world frame between ground truth and the fake estimate
WORLD = np.eye(4)
WORLD[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.4]).as_matrix()
WORLD[:3, 3] = [0.3, -0.2, 0.1]


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory) -> Path:
    from sgtool.synth import SynthConfig, write_scene

    out = tmp_path_factory.mktemp("eval_scene") / "scene"
    write_scene(
        out,
        SynthConfig(frames=SCENE_FRAMES, width=SCENE_W, height=SCENE_H, seed=3, novel=SCENE_NOVEL),
    )
    return out


def make_fake_run(
    scene: Path,
    run_dir: Path,
    *,
    holdout_every: int = 0,
    keyframe_every: int = 2,
    noise_cm: float = 0.5,
    seed: int = 0,
    frames: int | None = None,
) -> dict:
    """Write RUN/checkpoint.pt (the run-folder contract) for ``scene``; returns the state.
    ``frames``: only the first ``frames`` frames processed (an unfinished run)."""
    from sgtool.config import SlamConfig
    from sgtool.data import open_sequence
    from sgtool.map.gaussian_map import GaussianMap
    from sgtool.map.init import gaussians_from_frame
    from sgtool.run_folder import save_checkpoint
    from sgtool.semantics import class_prototypes, make_classifier
    from sgtool.semantics.prototypes import feature_targets

    seq = open_sequence(scene)
    cfg = SlamConfig()
    cfg.data.downscale = 1.0
    cfg.eval.holdout_every = holdout_every
    rng = np.random.default_rng(seed)
    n = len(seq) if frames is None else frames
    holdout = [i for i in range(n) if holdout_every and i > 0 and i % holdout_every == 0]
    keyframes = [i for i in range(0, n, keyframe_every) if i not in holdout]
    protos = class_prototypes(len(seq.class_names), 16, seed)
    classifier = make_classifier(protos)
    gmap = GaussianMap.empty(16)
    est, gts, stamps = [], [], []
    for i in range(n):
        f = seq[i]
        noise = np.eye(4)
        noise[:3, 3] = rng.normal(0, noise_cm / 100.0, 3)
        est.append(WORLD @ f.c2w @ noise)
        gts.append(f.c2w)
        stamps.append(f.timestamp)
    for i in keyframes:
        f = seq[i]
        labels = torch.from_numpy(f.labels)
        g = gaussians_from_frame(
            torch.from_numpy(f.rgb),
            torch.from_numpy(f.depth_m),
            feature_targets(labels, protos),
            seq.camera,
            torch.from_numpy(est[i]),
            subsample=1,
            opacity=0.99,
        )
        gmap.append(g)
    state = {
        "version": "test",
        "map": gmap.state_dict(),
        "c2w": np.stack(est),
        "timestamps": stamps,
        "keyframes": keyframes,
        "classifier": {k: v.detach() for k, v in classifier.state_dict().items()},
        "class_names": list(seq.class_names),
        "class_colors": [tuple(c) for c in seq.classes.colors],
        "camera": seq.camera.to_dict(),
        "next_frame": n,
        "config": cfg.to_dict(),
        "sequence": {
            "path": str(scene),
            "format": "replica",
            "name": scene.name,
            "start": 0,
            "stride": 1,
            "downscale": 1.0,
            "crop": 0,
            "max_frames": 0,
            "source_indices": list(range(n)),
        },
        "extra": {"holdout": holdout, "gt_c2w": gts, "frame_stats": []},
    }
    save_checkpoint(run_dir, state)
    return state


@pytest.fixture
def make_run():
    """The :func:`make_fake_run` builder (tests cannot import conftest under importlib mode)."""
    return make_fake_run


@pytest.fixture
def world() -> np.ndarray:
    """The rigid change of world frame between the fake estimate and the ground truth."""
    return WORLD.copy()


@pytest.fixture(autouse=True)
def _one_torch_thread(request):
    """Small torch ops are far slower with 2 threads on a busy 2-core machine (own tests only)."""
    if request.path.name == "test_reconstruction.py":
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def fake_run(synth_scene, tmp_path) -> Path:
    run = tmp_path / "run"
    make_fake_run(synth_scene, run, holdout_every=3)
    return run
