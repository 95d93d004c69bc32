"""Read a Gaussian PLY with plyfile and keep the Gaussians of one semantic class.

    python examples/ply_pick_class.py RUN/export/gaussians.ply CLASS OUT.ply

CLASS is a class name of the classes.json beside the PLY (`sgtool export --format ply` writes
both) or a class id. OUT.ply keeps every property of the picked Gaussians (docs/export.md:
x y z, f_dc_*, opacity, scale_*, rot_*, sem_*, label, rgb_*), so 3DGS viewers still open it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement


def class_id(ply_path: Path, name: str) -> int:
    """The id of class ``name`` from classes.json beside the PLY (or ``name`` as a number)."""
    if name.lstrip("-").isdigit():
        return int(name)
    names = json.loads((ply_path.parent / "classes.json").read_text())["names"]
    if name not in names:
        raise SystemExit(f"error: class {name!r} is not in {ply_path.parent / 'classes.json'}")
    return names.index(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ply", type=Path)
    ap.add_argument("cls")
    ap.add_argument("out", type=Path)
    args = ap.parse_args()

    vertex = PlyData.read(str(args.ply))["vertex"].data  # structured array, one row per Gaussian
    cid = class_id(args.ply, args.cls)
    picked = vertex[vertex["label"] == cid]
    xyz = np.stack([picked["x"], picked["y"], picked["z"]], axis=1)
    PlyData([PlyElement.describe(picked, "vertex")]).write(str(args.out))
    lo, hi = (xyz.min(0), xyz.max(0)) if len(xyz) else (np.zeros(3), np.zeros(3))
    print(
        f"class {args.cls} (id {cid}): {len(picked)} of {len(vertex)} Gaussians, "
        f"bounds {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m -> {args.out}"
    )


if __name__ == "__main__":
    main()
