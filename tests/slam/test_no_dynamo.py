"""A SLAM run never imports torch._dynamo: torch.optim.Optimizer's first add_param_group /
zero_grad in a process imports it (3-4 s of sympy & co.), so the tracker and the mapper use
FusedAdam, which takes those methods undecorated (docs/native.md, "FusedAdam")."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = """
import importlib.util, json, sys
from pathlib import Path
spec = importlib.util.spec_from_file_location("box_scene", sys.argv[1])
box_scene = importlib.util.module_from_spec(spec)
spec.loader.exec_module(box_scene)
from sgtool.config import load_config
from sgtool.slam.pipeline import SlamPipeline
cfg = load_config(None, [
    "device=cpu", "data.downscale=1.0", "semantics.source=gt",
    "tracking.iterations=6", "tracking.backtrack=0.5", "tracking.odometry=off",
    "mapping.iterations=2", "mapping.first_iterations=4", "keyframes.every=2",
    "checkpoint.every=2", *json.loads(sys.argv[3]),
])
p = SlamPipeline(cfg, box_scene.BoxSequence(n=int(sys.argv[4]), width=32, height=24))
p.run(Path(sys.argv[2]))
steps = [s.track_iterations for s in p.stats[1:]]
print(json.dumps({"dynamo": "torch._dynamo" in sys.modules, "track_iterations": steps,
                  "ba_seconds": p.timer.state().get("ba", 0.0)}))
"""


@pytest.mark.parametrize(
    ("extra", "frames"),
    [([], 4), (["ba.enabled=true", "ba.every=2"], 6)],
    ids=["track-map", "with-ba"],
)
def test_slam_run_does_not_import_dynamo(tmp_path, extra, frames):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    box = Path(__file__).with_name("box_scene.py")
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            SCRIPT,
            str(box),
            str(tmp_path / "run"),
            json.dumps(extra),
            str(frames),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert all(n > 0 for n in out["track_iterations"]), out  # the tracker's Adam did step
    if extra:
        assert out["ba_seconds"] > 0, out  # bundle adjustment did run
    assert not out["dynamo"], "a SLAM run imported torch._dynamo (a torch.optim optimiser?)"
