#!/usr/bin/env bash
# Everything that needs the GPU, in one device call (see bench/README.md "GPU").
#
# Built here with
#   CARGO_TARGET_DIR=/work/target-cuda cargo build --release \
#     -p kigan -p kigan-bench --features kigan/cuda,kigan-bench/cuda --bins
# and copied (stripped) into gpu-bin/ (gitignored), then on the device machine:
#   bash bench/scripts/gpu-session.sh infer data train eval pipeline   # results under $OUT
# (each word runs one step; a device call has 10 minutes, so the steps are split over
# calls and the machine is kept warm in between).
#
# Steps (each with its own time limit so that one slow step cannot eat the call):
#   1. ndarray ↔ cuda agreement and model latency (kigan-bench infer --agree),
#      N ∈ {8, 32, 128} agents, K ∈ {1, 20}, pooling once / every step, matmul
#      exact (the default) and native (TF32); `agree` runs the cuda unit test;
#   2. generated data: train (seed 1, 20 min), val (seed 3, 5 min), test (seed 2, 5 min);
#   3. training the paper-size model on the GPU for TRAIN_S seconds (SIGINT → final
#      checkpoint), samples/s from its JSON summary;
#   4. kigan eval of that checkpoint against CV and CA on the test recording (GPU);
#   5. the pipeline on the GPU: lossless at max speed, and real time on a 1-min
#      recording at both matmul precisions.
set -uo pipefail
BIN=${BIN:-gpu-bin}
OUT=${OUT:-/tmp/kigan-gpu-out}
TRAIN_S=${TRAIN_S:-240}
# JSONL: the infer sweep's output file under $OUT (one JSON object per case).
JSONL=${JSONL:-infer-cuda.jsonl}
mkdir -p "$OUT"
D=/tmp/kigan-data
mkdir -p $D
exec > >(tee -a "$OUT/session.log") 2>&1
step() { echo "== $(date +%T) $*"; }
if [ -f "$BIN/gpu-bin.tar.xz" ] && [ ! -x "$BIN/kigan-bench" ]; then
  tar -C "$BIN" -xJf "$BIN/gpu-bin.tar.xz"
fi

do_infer() {
step gpu
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
step infer sweep "($BIN → $JSONL)"
: > "$OUT/$JSONL"
# --agree compares with ndarray first and still times; the exit code says >1e-4.
# CASES / NATIVE_CASES: "pool:agents:k" words (default: the full sweep for both);
# CASE_S: the time limit of one case (JIT compilation + agreement on the CPU + timing).
ALL_CASES=$(for p in once every; do for n in 8 32 128; do for k in 1 20; do echo -n "$p:$n:$k "; done; done; done)
for mm in ${MATMUL:-exact native}; do
  cases=${CASES:-$ALL_CASES}
  [ "$mm" = native ] && cases=${NATIVE_CASES:-$cases}
  for c in $cases; do
    IFS=: read -r pool n k <<< "$c"
    timeout ${CASE_S:-60} "$BIN/kigan-bench" infer --device cuda --matmul $mm --agree --agents $n --k $k \
      --pool $pool --iters ${ITERS:-30} --warmup 5 --budget-s ${BUDGET_S:-6} --json >> "$OUT/$JSONL" \
      || echo "infer matmul=$mm n=$n k=$k pool=$pool exit $?"
  done
done
tail -n 3 "$OUT/$JSONL"
}

# The cfg(feature = "cuda") unit test of kigan-model (ndarray vs CUDA at exact
# precision, 2 scenes x 40 agents), built here with
#   CARGO_TARGET_DIR=/work/target-cuda cargo test --release -p kigan-model --features cuda --no-run
# and carried as $BIN/kigan-model-test.
do_agree() {
step agreement test
timeout ${AGREE_S:-300} "$BIN/kigan-model-test" agreement --test-threads 1 2>&1 | tail -n 8
echo "agreement test exit ${PIPESTATUS[0]}"
}

do_data() {
step data
"$BIN/kigan" synth --out $D/train --seed 1 --minutes 20
"$BIN/kigan" synth --out $D/val --seed 3 --minutes 5
"$BIN/kigan" synth --out $D/test --seed 2 --minutes 5
"$BIN/kigan" synth --out $D/live --seed 4 --minutes 1

}

do_train() {
step train "${TRAIN_STEPS:-${TRAIN_S}s}"
# TRAIN_STEPS: a step budget instead of the wall-clock one.
timeout -s INT "$TRAIN_S" "$BIN/kigan" train --device cuda --data $D/train --val $D/val \
  ${TRAIN_STEPS:+--max-steps $TRAIN_STEPS} --out $D/ckpt --no-progress --json > "$OUT/train-cuda.json"
echo "train exit $?"; cat "$OUT/train-cuda.json"
}

do_eval() {
step eval
timeout 180 "$BIN/kigan" eval --device cuda --checkpoint $D/ckpt --baseline cv --baseline ca \
  --data $D/test --json > "$OUT/eval-synth.json"
echo "eval exit $?"; head -c 600 "$OUT/eval-synth.json"
}

do_pipeline() {
[ -d $D/test ] || do_data
[ -f $D/ckpt/latest ] || TRAIN_S=60 do_train
step run max speed
timeout 180 "$BIN/kigan" run --device cuda --data $D/test --checkpoint $D/ckpt --lossless \
  --speed max --rolling-s 0 --report "$OUT/e2e-cuda-max.json" > /dev/null
echo "run exit $?"

for mm in ${MATMUL:-exact native}; do
  step "run real time (matmul $mm)"
  timeout 120 "$BIN/kigan" run --device cuda --gpu-matmul $mm --data $D/live --checkpoint $D/ckpt \
    --speed 1 --rolling-s 10 --report "$OUT/e2e-cuda-1x-$mm.json" > /dev/null
  echo "run exit $?"
done
}

# Table 3 / 4 style variants on the generated data, each trained for ABL_STEPS steps.
do_ablate() {
[ -d $D/test ] || do_data
ABL_STEPS=${ABL_STEPS:-120}
ck=()
for v in "full:" "no-traffic:--no-traffic" "no-motion:--no-motion" "no-physical:--no-physical" \
         "sgan:--pooling sgan" "no-pool:--pooling none"; do
  name=${v%%:*}; flags=${v#*:}
  step "ablate $name (${ABL_STEPS} steps)"
  timeout 100 "$BIN/kigan" train --device cuda --data $D/train --val $D/val \
    --max-steps "$ABL_STEPS" --out $D/abl-$name $flags --no-progress --json > $D/abl-$name.json
  echo "train $name exit $?"; ck+=(--checkpoint $D/abl-$name)
done
timeout 240 "$BIN/kigan" eval --device cuda "${ck[@]}" --baseline cv --data $D/test --json \
  > "$OUT/eval-ablate.json"
echo "eval exit $?"
python3 - "$D" > "$OUT/train-ablate.json" <<'PY'
import json, sys, glob, os
d = sys.argv[1]
print(json.dumps({os.path.basename(p)[4:-5]: json.load(open(p)) for p in sorted(glob.glob(d + "/abl-*.json"))}))
PY
}

# Real pedestrians (SinD Chongqing → Changchun) and ETH/UCY leave-one-out, carried in
# cache/devdata (copies of ../shared/data).
do_real() {
REAL_S=${REAL_S:-90}
R=${REAL:-cache/devdata}
step "peds train chongqing (${REAL_S}s)"
timeout -s INT "$REAL_S" "$BIN/kigan" train --device cuda --data $R/sind/chongqing_6_22_NR_1 \
  --out $D/ck-peds --no-progress --json > $D/train-peds.json
echo "exit $?"
timeout 120 "$BIN/kigan" eval --device cuda --checkpoint $D/ck-peds --baseline cv --baseline ca \
  --data $R/sind/changchun_pudong_507_009 --json > "$OUT/eval-peds.json"
for scene in ${ETH_SCENES:-eth zara1}; do
  step "eth/ucy $scene (${REAL_S}s)"
  timeout -s INT "$REAL_S" "$BIN/kigan" train --device cuda --eth-scene $scene --eth-root $R/eth_ucy \
    --out $D/ck-eth-$scene --no-progress --json > $D/train-eth-$scene.json
  echo "exit $?"
  timeout 120 "$BIN/kigan" eval --device cuda --checkpoint $D/ck-eth-$scene --baseline cv --baseline ca \
    --eth-scene $scene --eth-root $R/eth_ucy --json > $D/eval-eth-$scene.json
done
python3 - "$D" > "$OUT/real.json" <<'PY'
import json, sys, glob, os
d = sys.argv[1]
out = {}
for p in sorted(glob.glob(d + "/train-*.json")) + sorted(glob.glob(d + "/eval-eth-*.json")):
    try:
        out[os.path.basename(p)[:-5]] = json.load(open(p))
    except Exception as e:
        out[os.path.basename(p)[:-5]] = str(e)
print(json.dumps(out))
PY
}

for s in "$@"; do "do_$s"; done
step done
