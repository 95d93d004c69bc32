#!/usr/bin/env bash
# One prepared check of the CUDA path on a machine with an NVIDIA GPU: the gsplat backend
# against the torch reference (values and gradients: the cuda-marked tests), then
# `sgtool bench render` on CUDA for gsplat and the reference, then the SLAM loop on CUDA
# (gsplat + torch losses): `sgtool bench slam` on a 30-frame synthetic scene and, when
# present, on ../shared/data/tum_fr1_xyz (set TUM=... to point elsewhere) with the Open3D
# peer, and `sgtool slam --profile` (its phase table in slam-profile.txt). Needs a CUDA build of torch and
# gsplat in the environment (`pip install -e ".[cuda]"` into a CUDA torch environment).
#
#   PYTHON=.venv/bin/python scripts/gpu-check.sh      # results also written to $OUT or gpu-check/
#
# Exit codes: 0 all passed, 1 a test or a SLAM run failed, 3 no CUDA device or no gsplat
# (nothing was run).
set -u
py=${PYTHON:-python3}
out=${OUT:-gpu-check}
mkdir -p "$out"

"$py" - <<'PY' | tee "$out/environment.txt"
import importlib.util, sys
import torch
print(f"torch {torch.__version__}, CUDA build {torch.version.cuda}, "
      f"device available: {torch.cuda.is_available()}")
if torch.cuda.is_available():
    print(f"device: {torch.cuda.get_device_name(0)}")
spec = importlib.util.find_spec("gsplat")
print(f"gsplat: {'installed' if spec else 'missing'}")
if not torch.cuda.is_available():
    print("error: no CUDA device (or a CPU-only torch build); nothing to check", file=sys.stderr)
    sys.exit(3)
if spec is None:
    print('error: gsplat is not installed; pip install -e ".[cuda]"', file=sys.stderr)
    sys.exit(3)
PY
status=${PIPESTATUS[0]}
[ "$status" -eq 0 ] || exit "$status"

"$py" -m pytest -q -m cuda tests/render 2>&1 | tee "$out/pytest.txt"
tests=${PIPESTATUS[0]}
"$py" -m sgtool --device cuda bench render --backend gsplat --backend reference --json \
    | tee "$out/bench.json"
"$py" -m sgtool --device cuda bench render --backend gsplat --backend reference \
    --width 640 --height 480 --gaussians 200000 --json | tee -a "$out/bench.json"

slam=0
"$py" -m sgtool synth "$out/synth" --frames 30 --seed 0 --overwrite > /dev/null || slam=1
"$py" -m sgtool --device cuda bench slam "$out/synth" --json | tee "$out/bench_slam.json"
[ "${PIPESTATUS[0]}" -eq 0 ] || slam=1
tum=${TUM:-../shared/data/tum_fr1_xyz}
if [ -d "$tum" ]; then
    "$py" -m sgtool --device cuda bench slam "$tum" --peer open3d --json \
        | tee -a "$out/bench_slam.json"
    [ "${PIPESTATUS[0]}" -eq 0 ] || slam=1
fi
rm -rf "$out/slam-profile"
"$py" -m sgtool --device cuda slam "$out/synth" --out "$out/slam-profile" --profile \
    > "$out/slam-profile.txt" 2>&1 || slam=1
tail -n 20 "$out/slam-profile.txt"
[ "$tests" -eq 0 ] && [ "$slam" -eq 0 ] || exit 1
exit 0
