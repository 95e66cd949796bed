#!/usr/bin/env bash
# One device call of the converged-training recipe on a GPU box. The card trains one
# vehicle recipe alone (a launch-bound trainer needs the card and a free core to
# itself: sixteen processes beside it starved it, training.md), first at the trainer's
# rates, then a finishing round at a tenth of them from its best checkpoint. Meanwhile
# the box's CPU cores, one thread each, train the small models that run as fast on a
# core as on a share of the card: the ETH/UCY leave-one-out runs (a fixed step budget,
# resumed from SEED across calls until it is reached) and, if named, the SinD
# pedestrian recipes. Two calls make the campaign:
#
#   # call 1: the 12/12 vehicles on the card, the ETH/UCY runs start
#   GPU_BIN=cache/gpu-train CPU_BIN=cache/cpu-bins DATA=cache/devdata OUT=$OUT \
#     VEH=synth-vehicles bash bench/scripts/gpu-converge.sh
#   # call 2: the 12/18 vehicles, the SinD pedestrians, the ETH/UCY runs go on
#   ... SEED=cache/gpu-c1 VEH=synth-vehicles-p18 PED="sind-pedestrians sind-ped-from-cq sind-ped-from-cc" ...
#
# GPU_BIN holds `kigan` and `kigan-train` built with --features cuda (or a tarball of
# them), CPU_BIN a `kigan-train` built without (or its tarball); DATA a copy of
# ../shared/data's eth_ucy/ and the SinD pedestrian recordings. Knobs: GPU_MIN and
# FINISH_MIN (the card's two rounds, 4.3 and 1.9 minutes), CPU_MIN (the CPU runs'
# share of the call, 8.6), ETH (the ETH/UCY recipes; empty: none), ETH_ARGS, ETH_AUGMENT
# (their --augment; default PED_AUGMENT's, rotate), PED, PED_MIN (7), PED_ARGS (--small).
# INIT_FROM (a folder with one checkpoint folder per recipe name) starts every run from
# those weights instead of fresh ones (train-recipes.sh).
# Results under $OUT: results.tar.xz (every run's summary, log, loss curve and best
# checkpoint without optimizer state; nvidia-smi and load samples) and state.tar.xz
# (the latest checkpoint of every ETH/UCY run, optimizer included: SEED of the next call).
set -uo pipefail
: "${GPU_BIN:=cache/gpu-train}" "${CPU_BIN:=cache/cpu-bins}" "${DATA:=cache/devdata}"
: "${OUT:=/tmp/gpu-converge-out}" "${VEH:=synth-vehicles}" "${SEED:=}"
: "${GPU_MIN:=4.3}" "${FINISH_MIN:=1.9}" "${CPU_MIN:=8.6}" "${PED_MIN:=7}" "${PED:=}"
: "${ETH=eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2}"
: "${ETH_ARGS:=--small --noise-mix scene --max-steps 1800 --lr-half-life 600 --seed 7}"
W=$(mktemp -d); S=bench/scripts/train-recipes.sh
mkdir -p "$W/gbin" "$W/cbin" "$W/synth/s1" "$W/no/s1" "$W/no/drone-s1" "$W/g" "$W/e" "$W/p" "$OUT"
# One unpacked copy of each build, before any trainer starts.
for b in "$GPU_BIN:$W/gbin" "$CPU_BIN:$W/cbin"; do
  src=${b%%:*}; dst=${b#*:}
  if ls "$src"/*.tar.xz > /dev/null 2>&1; then
    for f in "$src"/*.tar.xz; do tar -C "$dst" -xJf "$f"; done
  else
    cp "$src"/kigan* "$dst"/
  fi
done
[ -n "$SEED" ] && [ -f "$SEED/state.tar.xz" ] && tar -C "$W" -xJf "$SEED/state.tar.xz"
# ETH/UCY and the pedestrians generate nothing: an empty SYNTH.
C=(DATA="$DATA" SYNTH="$W/no" BIN="$W/cbin" DEVICE=cpu BATCH=32 CFG= ETH_VALW="${ETH_VALW:-0}" PARALLEL=0
  PACK=0 FINISH_MIN=0 RAYON_NUM_THREADS=1)
p1=
if [ -n "$ETH" ]; then
  # shellcheck disable=SC2086
  env "${C[@]}" ARGS="$ETH_ARGS" MINUTES="$CPU_MIN" RESUME=1 RUNS="$W/e" OUT="$W/e-out" \
    PED_AUGMENT="${ETH_AUGMENT:-${PED_AUGMENT:-rotate}}" \
    bash $S $ETH > "$W/e.out" 2>&1 & p1=$!
fi
p2=
if [ -n "$PED" ]; then
  # shellcheck disable=SC2086
  env "${C[@]}" ARGS="${PED_ARGS:---small}" MINUTES="$PED_MIN" RUNS="$W/p" OUT="$W/p-out" \
    bash $S $PED > "$W/p.out" 2>&1 & p2=$!
fi
BIN="$W/gbin" DATA="$DATA" SYNTH="$W/synth" RUNS="$W/g" OUT="$W/g-out" MINUTES="$GPU_MIN" \
  FINISH_MIN="$FINISH_MIN" PARALLEL=0 PACK=0 bash $S "$VEH" > "$W/g.out" 2>&1 & p3=$!
( while sleep 30; do
    echo "$(date +%T) $(cut -d' ' -f1-3 /proc/loadavg) $(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader 2>/dev/null)"
  done ) > "$W/util.txt" 2>&1 & u=$!
# shellcheck disable=SC2086
wait $p1 $p2 $p3; kill $u
cd "$W" || exit 1
best=()
for d in g/* e/* p/*; do
  [ -f "$d/best" ] && best+=("$d/$(cat "$d/best")" "$d/best")
done
tar -cJf "$OUT/results.tar.xz" --exclude='optim_*' ./*.out util.txt ./*/*.json ./*/*.log \
  ./*/*/losses.jsonl "${best[@]}" 2>/dev/null
state=()
for d in e/*; do
  [ -f "$d/latest" ] && state+=("$d/$(cat "$d/latest")" "$d/latest" "$d/losses.jsonl")
  [ -f "$d/best" ] && state+=("$d/$(cat "$d/best")" "$d/best")
done
[ "${#state[@]}" -gt 0 ] && printf '%s\n' "${state[@]}" | sort -u | tar -cJf "$OUT/state.tar.xz" -T -
ls -la "$OUT"; tail -4 util.txt
for f in g.out e.out p.out; do [ -f "$f" ] && { echo "== $f"; grep -v '^$' "$f" | tail -12; }; done
