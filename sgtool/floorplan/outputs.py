"""Write a floor plan to ``RUN/floorplan/`` (the folder is replaced as a whole)::

map.pgm, map.yaml   ROS map_server occupancy map (sgtool.floorplan.rosmap)
semantic.png        class colours, legend, scale bar (sgtool.floorplan.picture)
semantic.npy        [rows, cols] int64 class id per cell, -1 unknown; image order like
                    map.pgm (row 0 = largest y)
floorplan.json      grid, floor height and how it was found (labels / plane / lowest points),
                    the world-to-plan rotation (null: the plan is world xy), band, counts,
                    class names
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np

from sgtool.floorplan.occupancy import Floorplan

FLOORPLAN_DIR = "floorplan"


def write_floorplan(run_dir: Path, plan: Floorplan, semantic: bool = True) -> Path:
    """Write the plan's files into ``run_dir/floorplan/``; returns that folder."""
    from sgtool.export.common import replace_dir_atomic
    from sgtool.floorplan.picture import write_semantic_png
    from sgtool.floorplan.rosmap import write_ros_map
    from sgtool.run_folder import atomic_write_bytes, json_safe, write_json

    run_dir = Path(run_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{FLOORPLAN_DIR}.", dir=run_dir))
    try:
        g = plan.grid
        write_ros_map(tmp, plan.codes, g.origin, g.resolution)
        if semantic:
            buf = io.BytesIO()
            np.save(buf, plan.semantic.astype(np.int64))
            atomic_write_bytes(tmp / "semantic.npy", buf.getvalue())
            write_semantic_png(tmp / "semantic.png", plan)
        write_json(
            tmp / "floorplan.json",
            json_safe(
                {
                    "origin": list(g.origin),
                    "resolution_m": g.resolution,
                    "width": g.width,
                    "height": g.height,
                    "floor_z_m": plan.floor_z,
                    "floor_from": plan.floor_from,
                    "world_to_plan": None
                    if plan.world_to_plan is None
                    else plan.world_to_plan.tolist(),
                    "height_band_m": list(plan.band),
                    "counts": plan.counts,
                    "class_names": plan.class_names,
                }
            ),
        )
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir_atomic(tmp, run_dir / FLOORPLAN_DIR)
    return run_dir / FLOORPLAN_DIR
