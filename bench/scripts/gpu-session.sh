#!/usr/bin/env bash
# Everything that needs the GPU, in one device call (see bench/README.md "GPU").
#
# Built here with
#   CARGO_TARGET_DIR=/work/target-cuda cargo build --release \
#     -p kigan-pipeline -p kigan-bench --features kigan-pipeline/cuda,kigan-bench/cuda --bins
# and copied (stripped) into gpu-bin/ (gitignored), then on the device machine:
#   bash bench/scripts/gpu-session.sh            # writes its results under $OUT
#
# Steps (each with its own time limit so that one slow step cannot eat the call):
#   1. ndarray ↔ cuda agreement and model latency (kigan-bench infer --agree),
#      N ∈ {8, 32, 128} agents, K ∈ {1, 20}, pooling once / every step;
#   2. generated data: train (seed 1, 20 min), val (seed 3, 5 min), test (seed 2, 5 min);
#   3. training the paper-size model on the GPU for TRAIN_S seconds (SIGINT → final
#      checkpoint), samples/s from its JSON summary;
#   4. kigan eval of that checkpoint against CV and CA on the test recording (GPU);
#   5. the pipeline on the GPU: lossless at max speed, and real time on a 1-min recording.
set -uo pipefail
BIN=${BIN:-gpu-bin}
OUT=${OUT:-/tmp/kigan-gpu-out}
TRAIN_S=${TRAIN_S:-240}
mkdir -p "$OUT"
D=/tmp/kigan-data
mkdir -p $D
exec > >(tee "$OUT/session.log") 2>&1
step() { echo "== $(date +%T) $*"; }

step gpu
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"

step infer sweep
: > "$OUT/infer-cuda.jsonl"
for pool in once every; do
  for n in 8 32 128; do
    for k in 1 20; do
      timeout 60 "$BIN/kigan-bench" infer --device cuda --agree --agents $n --k $k \
        --pool $pool --iters 30 --warmup 5 --json >> "$OUT/infer-cuda.jsonl" \
        || echo "infer n=$n k=$k pool=$pool failed ($?)"
    done
  done
done
tail -n 3 "$OUT/infer-cuda.jsonl"

step data
"$BIN/kigan" synth --out $D/train --seed 1 --minutes 20
"$BIN/kigan" synth --out $D/val --seed 3 --minutes 5
"$BIN/kigan" synth --out $D/test --seed 2 --minutes 5
"$BIN/kigan" synth --out $D/live --seed 4 --minutes 1

step train "${TRAIN_S}s"
timeout -s INT "$TRAIN_S" "$BIN/kigan" train --device cuda --data $D/train --val $D/val \
  --out $D/ckpt --no-progress --json > "$OUT/train-cuda.json"
echo "train exit $?"; cat "$OUT/train-cuda.json"

step eval
timeout 180 "$BIN/kigan" eval --device cuda --checkpoint $D/ckpt --baseline cv --baseline ca \
  --data $D/test --json > "$OUT/eval-synth.json"
echo "eval exit $?"; head -c 600 "$OUT/eval-synth.json"

step run max speed
timeout 180 "$BIN/kigan" run --device cuda --data $D/test --checkpoint $D/ckpt --lossless \
  --speed max --rolling-s 0 --report "$OUT/e2e-cuda-max.json" > /dev/null
echo "run exit $?"

step run real time
timeout 120 "$BIN/kigan" run --device cuda --data $D/live --checkpoint $D/ckpt \
  --speed 1 --rolling-s 10 --report "$OUT/e2e-cuda-1x.json" > /dev/null
echo "run exit $?"
step done
