"""sgtool: dense semantic SLAM with 3D Gaussian Splatting (SemGauss-SLAM)."""

import os as _os

# libgomp's default busy-wait (spin) after each parallel region costs the native renderer and
# torch's small ops up to 4x on 2 shared cores (measured, docs/native.md). Must be set before
# torch loads libgomp; a user's own setting wins.
_os.environ.setdefault("GOMP_SPINCOUNT", "1000")

__version__ = "0.1.0"
