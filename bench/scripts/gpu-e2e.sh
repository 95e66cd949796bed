#!/usr/bin/env bash
# The whole pipeline on a GPU box, serving the shipped `synth-vehicles` model, in one
# device call: the drone test recording (seed 2, 5 minutes) at max speed, lossless, on
# the card and, as the baseline on the same machine, on its CPU cores; then one minute
# in real time on the card. Reports (the runs' JSON) under $OUT.
#
#   # built here, stripped, packed:
#   CARGO_TARGET_DIR=/work/target-cuda cargo build --release -p kigan --features kigan/cuda --bins
#   # on the device machine:
#   BIN=cache/gpu-e2e OUT=$OUT bash bench/scripts/gpu-e2e.sh
#
# BIN holds `kigan` built with --features cuda (or a tarball of it). Knobs: MODEL
# (models/synth-vehicles), MAX_S / LIVE_S (time limits of a max-speed / real-time run),
# RUNS (which of cuda-max cpu-max cuda-1x to run; default all three).
set -uo pipefail
: "${BIN:=cache/gpu-e2e}" "${OUT:=/tmp/gpu-e2e-out}" "${MODEL:=models/synth-vehicles}"
: "${MAX_S:=200}" "${LIVE_S:=100}" "${RUNS:=cuda-max cpu-max cuda-1x}"
W=$(mktemp -d); mkdir -p "$OUT" "$W/bin"
if ls "$BIN"/*.tar.xz > /dev/null 2>&1; then
  for f in "$BIN"/*.tar.xz; do tar -C "$W/bin" -xJf "$f"; done
else
  cp "$BIN"/kigan "$W/bin/"
fi
K=$W/bin/kigan
exec > >(tee -a "$OUT/e2e.log") 2>&1
step() { echo "== $(date +%T) $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
nproc | tee "$OUT/nproc.txt"
step data
"$K" synth --out "$W/test" --seed 2 --minutes 5 --realism drone > /dev/null
"$K" synth --out "$W/live" --seed 2 --minutes 1 --realism drone > /dev/null
for dev in cuda cpu; do
  [[ " $RUNS " == *" $dev-max "* ]] || continue
  step "max speed, lossless, $dev"
  timeout "$MAX_S" "$K" run --device "$dev" --data "$W/test" --checkpoint "$MODEL" --lossless \
    --speed max --rolling-s 0 --report "$OUT/e2e-$dev-max.json" > /dev/null
  echo "exit $?"
done
if [[ " $RUNS " == *" cuda-1x "* ]]; then
  step "real time, cuda"
  timeout "$LIVE_S" "$K" run --device cuda --data "$W/live" --checkpoint "$MODEL" --speed 1 \
    --rolling-s 10 --report "$OUT/e2e-cuda-1x.json" > /dev/null
  echo "exit $?"
fi
python3 - "$OUT" <<'PY'
import json, sys, os
out = sys.argv[1]
for n in ["e2e-cuda-max", "e2e-cpu-max", "e2e-cuda-1x"]:
    p = os.path.join(out, n + ".json")
    if not os.path.exists(p):
        print(n, "no report"); continue
    m = json.load(open(p))
    lat = m["latency_ms"]["stages"].get("end_to_end", {})
    inf = m["latency_ms"]["stages"].get("infer", {})
    print(f"{n}: frames {m['frames']} windows {m['windows']} predictions {m['predictions']} "
          f"frames/s {m['throughput']['frames_per_s']:.1f} "
          f"e2e p50/p99 {lat.get('p50')}/{lat.get('p99')} infer p50/p99 {inf.get('p50')}/{inf.get('p99')} "
          f"minADE {m['ade']} CV {m['cv_ade']} dropped {m['dropped']['total']}")
PY
