#!/usr/bin/env bash
# Training throughput against batch size, one process alone: STEPS steps of the
# medium model on the generated drone vehicles at each batch in BATCHES, and the
# samples/s of each (agent-windows per second of training steps). Run on the device
# machine, with BIN holding kigan-train (--features cuda) and kigan:
#
#   BIN=cache/gpu-train OUT=$OUT bash bench/scripts/batch-probe.sh
set -uo pipefail
BIN=${BIN:-cache/gpu-train}
OUT=${OUT:-/tmp/batch-probe}
S=${SYNTH:-/tmp/kigan-synth}
STEPS=${STEPS:-30}
mkdir -p "$OUT"
for f in "$BIN"/*.tar.xz; do [ -f "$f" ] && tar -C "$BIN" -xJf "$f"; done
[ -d "$S/drone-s1" ] || "$BIN/kigan" synth --out "$S/drone-s1" --seed 1 --minutes "${TRAIN_MIN:-20}" --realism drone
[ -d "$S/drone-s3" ] || "$BIN/kigan" synth --out "$S/drone-s3" --seed 3 --minutes 5 --realism drone
for b in ${BATCHES:-64 256 1024}; do
  "$BIN/kigan-train" --data "$S/drone-s1" --val "$S/drone-s3" --val-windows 64 \
    --config trainer/configs/medium.toml ${ARGS:-} --device "${DEVICE:-cuda}" --batch "$b" \
    --max-steps "$STEPS" --k 20 --no-progress --json --out "/tmp/probe-$b" > "$OUT/probe-$b.json" 2> "$OUT/probe-$b.log"
  python3 -c "import json; s=json.load(open('$OUT/probe-$b.json')); print('batch $b:', s['steps'], 'steps', round(s['samples_per_s']), 'samples/s')" \
    || tail -3 "$OUT/probe-$b.log"
done
