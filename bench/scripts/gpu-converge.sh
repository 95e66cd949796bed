#!/usr/bin/env bash
# One device call of the converged-training recipe: the GPU trains one vehicle recipe
# alone (a launch-bound trainer needs the card and a free core to itself; sixteen
# processes beside it starved it, training.md), first at the trainer's rates, then a
# finishing round at a tenth of them from the best checkpoint; meanwhile the five
# ETH/UCY leave-one-out runs train on the machine's CPU cores, one thread each, in two
# variants (noise per scene at seed 7; with a decaying rate), leaving cores free.
#
#   GPU_BIN=cache/gpu-train CPU_BIN=cache/cpu-bins DATA=cache/devdata OUT=$OUT \
#     bash bench/scripts/gpu-converge.sh
#
# GPU_BIN holds `kigan` and `kigan-train` built with --features cuda (or a tarball of
# them), CPU_BIN a `kigan-train` built without (or its tarball); DATA a copy of
# ../shared/data's eth_ucy/ and the SinD pedestrian recordings. Knobs: VEH (the vehicle
# recipe, synth-vehicles), GPU_MIN / FINISH_MIN (its two rounds, 4.3 and 1.9 minutes),
# ETH_MIN (6.3). Results under $OUT: a/ and b/ (the ETH/UCY variants) and g/ (the
# vehicles), each a summaries and a best-checkpoint tarball, and logs.tar.xz.
set -uo pipefail
: "${GPU_BIN:=cache/gpu-train}" "${CPU_BIN:=cache/cpu-bins}" "${DATA:=cache/devdata}"
: "${OUT:=/tmp/gpu-converge-out}" "${VEH:=synth-vehicles}"
: "${GPU_MIN:=4.3}" "${FINISH_MIN:=1.9}" "${ETH_MIN:=6.3}"
W=$(mktemp -d); S=bench/scripts/train-recipes.sh
L="eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2"
# An empty SYNTH for the ETH/UCY runs (nothing generated); the vehicles' is generated.
mkdir -p "$W/synth/s1" "$W/no/s1" "$W/no/drone-s1" "$W/ba" "$W/bb" "$OUT/a" "$OUT/b" "$OUT/g"
# Each invocation unpacks its BIN's tarballs: one copy each, so none overwrites a
# binary another is running.
cp "$CPU_BIN"/* "$W/ba/"; cp "$CPU_BIN"/* "$W/bb/"
E=(DATA="$DATA" SYNTH="$W/no" DEVICE=cpu BATCH=32 CFG= ETH_VALW=512 PARALLEL=0 MINUTES="$ETH_MIN" RAYON_NUM_THREADS=1)
env "${E[@]}" BIN="$W/ba" ARGS="--small --noise-mix scene --seed 7" RUNS="$W/a" OUT="$OUT/a" \
  bash $S $L > "$W/a.out" 2>&1 & p1=$!
env "${E[@]}" BIN="$W/bb" ARGS="--small --noise-mix scene --lr-half-life 200" RUNS="$W/b" OUT="$OUT/b" \
  bash $S $L > "$W/b.out" 2>&1 & p2=$!
BIN="$GPU_BIN" DATA="$DATA" SYNTH="$W/synth" RUNS="$W/g" OUT="$OUT/g" MINUTES="$GPU_MIN" \
  FINISH_MIN="$FINISH_MIN" PARALLEL=0 bash $S "$VEH" > "$W/g.out" 2>&1 & p3=$!
( while sleep 30; do
    echo "$(date +%T) $(cat /proc/loadavg) $(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader 2>/dev/null)"
  done ) > "$W/util.txt" 2>&1 & u=$!
wait $p1 $p2 $p3; kill $u
# At most 8 files come back: no resume state (latest-*) this time.
rm -f "$OUT"/*/latest-*.tar.xz
tar -C "$W" -cJf "$OUT/logs.tar.xz" a.out b.out g.out util.txt
tail -12 "$W/a.out" "$W/b.out" "$W/g.out"; ls -la "$OUT"/*
