#!/bin/bash
# Synthetic seed sweep of the `synthetic` recipe (issue 13): for each SPEED:SEED, render a
# 60-frame scene (`sgtool synth --frames 60 --seed SEED --speed SPEED`, kept between calls),
# run `sgtool slam --recipe synthetic` on it and append one JSON line of metrics to
# OUT/sweep.jsonl. Run it niced on a shared machine; one run at a time.
# usage: scripts/seed-sweep.sh OUT LABEL SPEED:SEED ...   e.g. scripts/seed-sweep.sh /tmp/sweep main 1:0 2:0
set -u
OUT=$1; LABEL=$2; shift 2
mkdir -p "$OUT/scenes" "$OUT/runs"
for ss in "$@"; do
  sp=${ss%%:*}; sd=${ss##*:}
  S=$OUT/scenes/sp${sp}_s${sd}; R=$OUT/runs/${LABEL}_sp${sp}_s${sd}
  [ -d "$S" ] || sgtool synth "$S" --frames 60 --seed "$sd" --speed "$sp" > /dev/null
  rm -rf "$R"
  t0=$(date +%s); load=$(cut -d' ' -f1 /proc/loadavg)
  sgtool slam "$S" --out "$R" --recipe synthetic > "$R.log" 2>&1
  rc=$?
  python - "$R" "$sp" "$sd" "$LABEL" "$rc" "$load" "$t0" >> "$OUT/sweep.jsonl" <<'PY'
import json, sys, time
r, sp, sd, label, rc, load, t0 = sys.argv[1:]
try:
    m = json.load(open(f"{r}/metrics.json"))
except (OSError, ValueError) as e:
    m = {"error": str(e)}
keys = ["ate_rmse_cm", "ate_max_cm", "psnr_db", "depth_l1_cm", "miou", "track_failures",
        "track_recovered", "seconds_per_frame", "frames", "error"]
row = {"label": label, "speed": float(sp), "seed": int(sd), "rc": int(rc),
       "load_start": float(load), "wall_s": int(time.time()) - int(t0)}
row.update({k: m[k] for k in keys if k in m})
print(json.dumps(row))
PY
done
