#!/usr/bin/env bash
# Trains the shipped models (and the A/B runs that chose the trainer's defaults) on
# one GPU, all at once: the model is launch-bound, so concurrent processes share the
# card (each run's samples/s is in its summary). Run on the device machine:
#
#   BIN=gpu-train DATA=cache/devdata MINUTES=8 bash bench/scripts/train-recipes.sh all
#
# BIN holds `kigan-train` (built with --features cuda) and `kigan` (any build; used for
# `kigan synth`); DATA holds a copy of ../shared/data's eth_ucy/ and the two SinD
# pedestrian recordings under sind/. Words: recipe names, `ship` (the shipped
# models), `ab` (the A/B runs), `tables` (the paper's Tables 2-4: VAP-Net, Social-GAN
# pooling, no pooling and the three encoder ablations of the TAB_BASE recipe, default
# synth-vehicles, each with the seeds in TAB_SEEDS, default "1 2 3") or `all`. RESUME=1 continues runs found under $RUNS.
# Each run writes $RUNS/<name>/ (checkpoints, losses.jsonl), <name>.log and
# <name>.json (the run summary); the packed results land under $OUT.
#
# A finishing round at a tenth of the learning rate, on this machine's CPU, two runs at
# a time, starting from the shipped models (each keeps its configuration):
#
#   BIN=target/release DATA=../shared/data SYNTH=cache/data-synth DEVICE=cpu BATCH=32 \
#     ETH_VALW=512 INIT_FROM=models ARGS="--lr-g 1e-4 --lr-d 1e-4 --variety agent" PARALLEL=2 \
#     MINUTES=6 PACK=0 RUNS=cache/finish OUT=cache/finish-out bash bench/scripts/train-recipes.sh ship
#
# FINISH_MIN=M adds that round on the same device: every run goes on for M minutes
# from its best checkpoint at a tenth of the learning rates, into <name>-fin (packed as
# a run of its own).
#
# Knobs: SYNTH (where the generated seeds 1 and 3 are, default $DATA/synth), TRAIN_MIN
# (minutes of the drone training seed when it is generated, 20), BATCH
# (64), CFG (the model configuration file; empty: the trainer's own, or --small in
# ARGS), ETH_VALW (ETH/UCY validation windows, 1024), AB_BASE (the recipe the A/B runs
# flip one switch of), AB_HALF_LIFE (steps, for ab-lr-decay; 120), INIT_FROM (a folder of models:
# each run starts from INIT_FROM/<name> and CFG is not used), ARGS (added to every
# run), PARALLEL (runs at a time, default 4: fifteen at once filled an H100's 80 GB and
# one run died of it; five at once gave 1.2× the samples/s of one alone, training.md),
# GPU_RUNS (with DEVICE=cuda, only the first GPU_RUNS runs use the card; the others
# train on this machine's CPU cores, one thread each: a small model trains about as
# fast on one core as its share of a time-sliced GPU), SEED_RUNS (a folder of tarballs
# a previous call packed: unpacked into $RUNS first, so that RESUME=1 continues them)
# and LATEST=all (pack the latest checkpoint, optimizer state included, of every run,
# not only of the shipped models).
set -uo pipefail
BIN=${BIN:-gpu-train}
DATA=${DATA:-cache/devdata}
OUT=${OUT:-/tmp/kigan-train-out}
RUNS=${RUNS:-/tmp/kigan-runs}
MINUTES=${MINUTES:-8}
DEVICE=${DEVICE:-cuda}
CFG=${CFG-trainer/configs/medium.toml}
mkdir -p "$OUT" "$RUNS" "$DATA"
if [ -n "${SEED_RUNS:-}" ]; then
  for f in "$SEED_RUNS"/*.tar.xz; do [ -f "$f" ] && tar -C "$RUNS" -xJf "$f"; done
fi
for f in "$BIN"/*.tar.xz; do [ -f "$f" ] && tar -C "$BIN" -xJf "$f"; done
KT="$BIN/kigan-train"
K="$BIN/kigan"
S=${SYNTH:-$DATA/synth}
BATCH=${BATCH:-64}
ETH_VALW=${ETH_VALW:-1024}
PARALLEL=${PARALLEL:-4}
# The generated vehicles: train on seed 1, validate on seed 3; seed 2 is the test
# (and the main job's serving) recording. drone-s* have the drone realism profile
# (the shipped model's data), s* are the idealised ones.
if [ ! -d "$S/s1" ]; then
  "$K" synth --out "$S/s1" --seed 1 --minutes 20 && "$K" synth --out "$S/s3" --seed 3 --minutes 5
fi
if [ ! -d "$S/drone-s1" ]; then
  "$K" synth --out "$S/drone-s1" --seed 1 --minutes "${TRAIN_MIN:-20}" --realism drone &&
    "$K" synth --out "$S/drone-s3" --seed 3 --minutes 5 --realism drone
fi
CQ="$DATA/sind/chongqing_6_22_NR_1"
CC="$DATA/sind/changchun_pudong_507_009"
# What every run gets (the first round adds its budget and the plateau halving).
BASE="--epochs 10000 --k 20 --batch $BATCH --no-progress --json --keep 2 --early-stop 12 ${ARGS:-}"
COMMON="$BASE --max-minutes $MINUTES --lr-patience 4"
[ -z "${INIT_FROM:-}" ] && [ -n "$CFG" ] && COMMON="--config $CFG $COMMON"
VEH="--data $S/drone-s1 --val $S/drone-s3 --val-windows 512"
VEH_SMOOTH="--data $S/s1 --val $S/s3 --val-windows 512"
PED="--augment ${PED_AUGMENT:-rotate}"

recipe() {
  case "$1" in
    synth-vehicles)      echo "$VEH" ;;
    synth-vehicles-p18)  echo "$VEH --pred 18" ;;
    # For sites whose roads run another way than the generated intersection's: every
    # training scene turned by a random angle, checkpoints ranked by the mean
    # validation at four turns (run with INIT_FROM: a fine-tuning of synth-vehicles).
    synth-vehicles-rot)      echo "$VEH --augment rotate --val-rotate 0,15,30,45 --lr-g 3e-4 --lr-d 1.5e-4" ;;
    synth-vehicles-rot-slow) echo "$VEH --augment rotate --val-rotate 0,15,30,45 --lr-g 1e-4 --lr-d 5e-5" ;;
    synth-vehicles-p18-rot)  echo "$VEH --pred 18 --augment rotate --val-rotate 0,15,30,45 --lr-g 3e-4 --lr-d 1.5e-4" ;;
    # The 12/18 vehicles started from the shipped 12/12 model (no weight depends on the
    # horizon), fine-tuned at the rates and turns that made it.
    # (its starting point: start_of below).
    synth-vehicles-p18-ft)   echo "$VEH --pred 18 --augment rotate --val-rotate 0,15,30,45 --lr-g 3e-4 --lr-d 1.5e-4" ;;
    synth-smooth)        echo "$VEH_SMOOTH" ;;
    synth-smooth-p18)    echo "$VEH_SMOOTH --pred 18" ;;
    sind-pedestrians)    echo "--data $CQ $CC --val-fraction 0.2 $PED --val-windows 0 --epochs-per-checkpoint 4" ;;
    sind-ped-from-cq)    echo "--data $CQ --val-fraction 0.2 $PED --val-windows 0 --epochs-per-checkpoint 8" ;;
    sind-ped-from-cc)    echo "--data $CC --val-fraction 0.2 $PED --val-windows 0 --epochs-per-checkpoint 8" ;;
    eth-ucy-eth|eth-ucy-hotel|eth-ucy-univ|eth-ucy-zara1|eth-ucy-zara2)
      echo "--eth-scene ${1#eth-ucy-} --eth-root $DATA/eth_ucy $PED --val-windows $ETH_VALW --epochs-per-checkpoint 2" ;;
    # A/B of the defaults: the AB_BASE recipe (synth-vehicles unless set) as it is and
    # with one switch flipped.
    ab-base)             recipe "${AB_BASE:-synth-vehicles}" ;;
    ab-variety-agent)    echo "$(recipe "${AB_BASE:-synth-vehicles}") --variety agent" ;;
    ab-displacement)     echo "$(recipe "${AB_BASE:-synth-vehicles}") --loss-space displacement" ;;
    ab-clip-per-tensor)  echo "$(recipe "${AB_BASE:-synth-vehicles}") --clip-mode per-tensor" ;;
    ab-no-adversary)     echo "$(recipe "${AB_BASE:-synth-vehicles}") --adv-weight 0" ;;
    ab-lr-decay)         echo "$(recipe "${AB_BASE:-synth-vehicles}") --lr-half-life ${AB_HALF_LIFE:-120}" ;;
    ab-cv-residual)      echo "$(recipe "${AB_BASE:-synth-vehicles}") --decoder cv-residual" ;;
    # The paper's Tables 2-4: the TAB_BASE recipe (synth-vehicles unless set) with one
    # pooling or one encoder changed, seed N: tab-<variant>-<N>. The noise per agent
    # and the per-agent ranking of checkpoints are pinned: they were the trainer's
    # defaults when the Tables' protocol was fixed, and every seed of a table trains alike.
    tab-*-[0-9]*)
      local v=${1#tab-}; local seed=${v##*-}; v=${v%-*}
      local base; base=$(recipe "${TAB_BASE:-synth-vehicles}") || return 1
      case "$v" in
        vap) ;; sgan) base="$base --pooling sgan" ;; nopool) base="$base --pooling none" ;;
        no-traffic|no-motion|no-physical) base="$base --$v" ;;
        *) return 1 ;;
      esac
      echo "$base --seed $seed --noise-mix agent --select agent" ;;
    *) return 1 ;;
  esac
}
# The checkpoint a recipe's first round starts from (empty: fresh weights); INIT_FROM
# overrides it for every run.
start_of() {
  if [ -n "${INIT_FROM:-}" ]; then echo "$INIT_FROM/$1"; return; fi
  case "$1" in
    synth-vehicles-p18-ft) echo "${MODELS:-models}/synth-vehicles" ;;
  esac
}
SHIP="synth-vehicles sind-pedestrians sind-ped-from-cq sind-ped-from-cc eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2"
EXTRA="synth-vehicles-p18"
AB="ab-base ab-variety-agent ab-displacement ab-clip-per-tensor ab-no-adversary ab-lr-decay ab-cv-residual"
TABLES=""
for v in vap sgan nopool no-traffic no-motion no-physical; do
  for seed in ${TAB_SEEDS:-1 2 3}; do TABLES="$TABLES tab-$v-$seed"; done
done
names=()
for w in "$@"; do
  case "$w" in
    ship) names+=($SHIP) ;;
    ab) names+=($AB) ;;
    tables) names+=($TABLES) ;;
    all) names+=($SHIP $EXTRA $AB) ;;
    *) names+=("$w") ;;
  esac
done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null
echo "$(date +%T) starting ${#names[@]} runs: ${names[*]}"
i=0
for n in "${names[@]}"; do
  dev=$DEVICE; threads=""
  if [ "$DEVICE" = cuda ] && [ -n "${GPU_RUNS:-}" ] && [ "$i" -ge "$GPU_RUNS" ]; then
    dev=cpu; threads=1
  fi
  i=$((i + 1))
  args=$(recipe "$n") || { echo "unknown recipe $n"; continue; }
  extra=""
  [ "${RESUME:-0}" = 1 ] && [ -f "$RUNS/$n/latest" ] && extra="--resume"
  start=$(start_of "$n"); [ -n "$start" ] && extra="$extra --init-from $start"
  while [ "$PARALLEL" -gt 0 ] && [ "$(jobs -r | wc -l)" -ge "$PARALLEL" ]; do sleep 5; done
  # shellcheck disable=SC2086
  ( RAYON_NUM_THREADS=${threads:-${RAYON_NUM_THREADS:-}} RUST_LOG=info "$KT" $args --device $dev $COMMON --out "$RUNS/$n" $extra > "$RUNS/$n.json" 2> "$RUNS/$n.log"; \
    echo "$(date +%T) $n exit $?" ) &
  sleep 1
done
wait_all() {
  while [ "$(jobs -r | wc -l)" -gt 0 ]; do
    sleep 30
    nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader >> "$OUT/gpu-util.txt" 2>/dev/null
  done
  wait
}
wait_all
# The finishing round (FINISH_MIN > 0): each run goes on from its best checkpoint at a
# tenth of the trainer's learning rates (FINISH_LR_G / FINISH_LR_D) into <name>-fin.
if [ "${FINISH_MIN:-0}" != 0 ]; then
  first=("${names[@]}"); names=()
  for n in "${first[@]}"; do
    names+=("$n")
    [ -f "$RUNS/$n/best" ] || continue
    # The round's own rates come last, so they replace any the recipe or ARGS name (a
    # flag given twice takes its last value; kigan-train built before ab100d9 refuses it).
    args=$(recipe "$n")
    names+=("$n-fin")
    while [ "$PARALLEL" -gt 0 ] && [ "$(jobs -r | wc -l)" -ge "$PARALLEL" ]; do sleep 5; done
    # shellcheck disable=SC2086
    ( RUST_LOG=info "$KT" $args --device $DEVICE $BASE --max-minutes "$FINISH_MIN" \
        --lr-g "${FINISH_LR_G:-1e-4}" --lr-d "${FINISH_LR_D:-5e-5}" \
        --init-from "$RUNS/$n/$(cat "$RUNS/$n/best")" --out "$RUNS/$n-fin" \
        > "$RUNS/$n-fin.json" 2> "$RUNS/$n-fin.log"; echo "$(date +%T) $n-fin exit $?" ) &
    sleep 1
  done
  wait_all
fi
# Pack (the device returns at most 8 files of 16 MiB): summaries, logs, loss curves
# and GPU facts; the best checkpoint of each run without its optimizer state; the
# latest of each shipped model with it (for RESUME=1), in two halves.
cp "$OUT"/gpu*.txt "$RUNS"/ 2>/dev/null; rm -f "$OUT"/gpu*.txt
cd "$RUNS" || exit 1
tar -cJf "$OUT/summaries.tar.xz" ./*.json ./*.log ./*.txt ./*/losses.jsonl 2>/dev/null
best=(); latest=()
for n in "${names[@]}"; do
  [ -f "$n/best" ] && best+=("$n/$(cat "$n/best")" "$n/best")
  case " $SHIP ${LATEST:-} " in *" $n "*|*" all "*) [ -f "$n/latest" ] && latest+=("$n/$(cat "$n/latest")" "$n/latest") ;; esac
done
[ "${#best[@]}" -gt 0 ] && [ "${PACK:-1}" = 1 ] && tar -cJf "$OUT/best.tar.xz" --exclude='optim_*' "${best[@]}"
half=$(( (${#latest[@]} / 4) * 2 ))
[ "$half" -gt 0 ] && [ "${PACK:-1}" = 1 ] && tar -cJf "$OUT/latest-1.tar.xz" "${latest[@]:0:$half}"
[ "${#latest[@]}" -gt "$half" ] && [ "${PACK:-1}" = 1 ] && tar -cJf "$OUT/latest-2.tar.xz" "${latest[@]:$half}"
ls -la "$OUT"
for n in "${names[@]}"; do
  python3 -c "import json,sys; s=json.load(open('$n.json')); print('$n', s['steps'], 'steps', s['epochs'], 'epochs', round(s['samples_per_s']), 'samples/s', 'best', s['best_val_ade'], 'D', round(s['last']['d'],3), 'acc', round(s['last']['d_acc_real'],2), round(s['last']['d_acc_fake'],2))" 2>/dev/null || { echo "$n: no summary"; tail -3 "$n.log"; }
done
