"""Run SLAM on an RGB-D sequence folder from Python and print its metrics.

    python examples/slam_from_python.py SEQ RUN [--set key=value ...]

SEQ is any supported dataset folder (docs/formats/), e.g. one written by `sgtool synth`; RUN is
the new run folder (docs/outputs.md). The recipe is the dataset's own (synthetic for
`sgtool synth` output); ``--set`` overrides keys as `sgtool slam --set` does.
"""

from __future__ import annotations

import argparse
import json
import logging

from sgtool import api
from sgtool.slam.run import default_recipe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq")
    ap.add_argument("run")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    cfg = api.load_config(default_recipe(args.seq, None), args.overrides)

    def on_frame(pipeline, stats) -> None:  # called after every frame
        print(f"frame {stats.index}: {stats.num_gaussians} Gaussians, {stats.seconds:.2f} s")

    run_dir, metrics = api.run_slam(args.seq, args.run, cfg, on_frame=on_frame)
    keys = ("frames", "num_gaussians", "ate_rmse_cm", "psnr_db", "depth_l1_cm", "miou")
    print(json.dumps({k: metrics[k] for k in keys if k in metrics}))
    print(f"run folder: {run_dir}")


if __name__ == "__main__":
    main()
