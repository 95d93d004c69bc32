"""Per-phase timing: the table adds up to the run's seconds, phases land where they run."""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import pytest

from sgtool.config import load_config
from sgtool.slam.metrics import run_metrics
from sgtool.slam.pipeline import SlamPipeline
from sgtool.slam.timing import PHASES, PhaseTimer, format_table

_spec = importlib.util.spec_from_file_location(
    "box_scene", Path(__file__).with_name("box_scene.py")
)
box_scene = importlib.util.module_from_spec(_spec)
sys.modules["box_scene"] = box_scene
_spec.loader.exec_module(box_scene)

REQUIRED = (
    "track_render", "track_loss", "track_backward", "track_optimizer", "map_render", "map_loss",
    "map_backward", "map_optimizer", "densify", "prune", "keyframes", "ba", "io", "other",
)  # fmt: skip


def test_timer_accumulates_blocks_and_other_is_the_remainder():
    tm = PhaseTimer()
    for _ in range(3):
        with tm("map_loss"):
            time.sleep(0.01)
    tm.add("io", 0.5)
    table = tm.table(total_s=1.0)
    assert list(table) == list(PHASES) and set(REQUIRED) <= set(table)
    assert 0.03 <= table["map_loss"] < 0.2
    assert table["io"] == 0.5 and table["track_render"] == 0.0
    assert table["other"] == pytest.approx(1.0 - 0.5 - table["map_loss"], abs=1e-12)
    assert sum(table.values()) == pytest.approx(1.0, abs=1e-12)
    restored = PhaseTimer()
    restored.load(tm.state() | {"unknown": 3.0})
    assert restored.table(1.0) == table


def test_format_table_rows_share_and_per_frame():
    text = format_table({"track_render": 3.0, "map_loss": 1.0, "other": 0.0}, frames=4)
    lines = text.splitlines()
    assert lines[0].split() == ["phase", "seconds", "share", "ms/frame"]
    assert lines[1].split() == ["track_render", "3.00", "75.0%", "750.0"]
    assert lines[-1].split() == ["total", "4.00", "100.0%", "1000.0"]
    assert len({len(line) for line in lines}) == 1  # aligned columns


@pytest.mark.slow
def test_pipeline_timing_adds_up_to_seconds(tmp_path):
    cfg = load_config(None, ["device=cpu", "render.backend=reference", "data.downscale=1.0",
                             "tracking.iterations=4", "mapping.iterations=2",
                             "mapping.first_iterations=3", "keyframes.every=2",
                             "checkpoint.every=2"])  # fmt: skip
    p = SlamPipeline(cfg, box_scene.BoxSequence(n=3, width=32, height=24))
    p.run(tmp_path)
    m = run_metrics(p)
    t = m["timing_s"]
    assert set(REQUIRED) <= set(t)
    assert sum(t.values()) == pytest.approx(m["seconds"], rel=1e-9)
    for k in ("track_render", "track_backward", "track_optimizer", "map_render", "map_loss",
              "map_backward", "map_optimizer", "densify", "keyframes", "io"):  # fmt: skip
        assert t[k] > 0, k
    assert t["ba"] == 0.0 and t["odometry"] == 0.0  # both off in this config
    # the tracker and mapper time into the pipeline's timer, nothing is counted twice
    assert p.tracker.timer is p.timer and p.mapper.timer is p.timer
    assert t["other"] < 0.5 * m["seconds"]
