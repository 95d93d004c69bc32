"""Reading overhead of the recording formats: frames per second of decoding each, next to the
generic folder format's, on the same frames (a `sgtool synth` scene), in one process.

    PYTHONPATH=. python scripts/bench_recordings.py [--width 320 --height 240 --frames 20]

Prints JSON: per format the seconds to open (index) the recording and the frames per second of
``seq[i]`` over every frame (best of ``--repeat`` passes), and the ratio to the folder format.
Record3D and Stray store colour at ``--colour-scale`` x the depth size (phones: 7.5x).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2


def _write_folder(path: Path, raw) -> Path:
    (path / "rgb").mkdir(parents=True)
    (path / "depth").mkdir()
    for i in range(len(raw.rgb)):
        cv2.imwrite(str(path / "rgb" / f"{i:04d}.png"), cv2.cvtColor(raw.rgb[i], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(path / "depth" / f"{i:04d}.png"), raw.depth_mm[i])
    c = raw.camera
    cam = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy}
    (path / "camera.json").write_text(json.dumps({**cam, "depth_scale": 1000}))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--colour-scale", type=int, default=2)
    args = ap.parse_args()

    from sgtool.data import open_sequence
    from sgtool.data import write_recordings as wr
    from sgtool.synth import SynthConfig, write_scene

    with tempfile.TemporaryDirectory(prefix="sgtool-bench-rec-") as tmp:
        tmp = Path(tmp)
        cfg = SynthConfig(frames=args.frames, width=args.width, height=args.height, seed=0)
        write_scene(tmp / "scene", cfg)
        raw = wr.frames_from_sequence(open_sequence(tmp / "scene"))
        s = args.colour_scale
        targets = {
            "folder": lambda p: _write_folder(p, raw),
            "rosbag (ROS 1, raw Image)": lambda p: wr.write_rosbag(p.with_suffix(".bag"), raw),
            "rosbag (ROS 1, PNG + compressedDepth)": lambda p: wr.write_rosbag(
                p.with_suffix(".bag"), raw, compressed=True
            ),
            "rosbag (ROS 2 sqlite3, raw)": lambda p: wr.write_rosbag(p, raw, storage="sqlite3"),
            "rosbag (ROS 2 MCAP, raw)": lambda p: wr.write_rosbag(p, raw, storage="mcap"),
            "realsense (aligned)": lambda p: wr.write_realsense_bag(p.with_suffix(".bag"), raw),
            "record3d": lambda p: wr.write_record3d(p.with_suffix(".r3d"), raw, colour_scale=s),
            "stray": lambda p: wr.write_stray(p, raw, colour_scale=s),
        }
        rows = {}
        for k, (name, write) in enumerate(targets.items()):
            path = write(tmp / f"rec{k}")
            t0 = time.perf_counter()
            seq = open_sequence(path)
            t_open = time.perf_counter() - t0
            best = float("inf")
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                for i in range(len(seq)):
                    seq[i]
                best = min(best, time.perf_counter() - t0)
            rows[name] = {
                "format": seq.format_name,
                "open_s": round(t_open, 4),
                "fps": round(len(seq) / best, 1),
            }
        base = rows["folder"]["fps"]
        for r in rows.values():
            r["vs_folder"] = round(r["fps"] / base, 2)
    print(json.dumps({"frames": args.frames, "depth_size": [args.width, args.height],
                      "colour_scale_phone": s, "results": rows}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
