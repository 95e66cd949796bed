#!/usr/bin/env bash
# A/B of the stillness augmentation (`kigan-train --still-share`) on ETH/UCY in one
# device call (its CPU cores, one thread a run): every shipped leave-one-out model goes
# on from its weights (noise scale set back to 1, fresh optimizers) with its own recipe
# for MIN minutes, once per share in SHARES, side by side, same seed: the runs
# `eth-ucy-<scene>-still-<share>` of bench/scripts/finetune-ab.sh, whose knobs (MIN,
# VAL, RATES, SEED, DATA, OUT) apply. Every run's best checkpoint (no optimizer state),
# summary and log come back in $OUT/runs.tar.xz.
#
#   # here: cargo build --release -p kigan-trainer --bins; strip + xz kigan-train into BIN
#   BIN=cache/still-ab DATA=cache/devdata OUT=$OUT bash bench/scripts/still-ab.sh
set -uo pipefail
: "${SHARES:=0 0.5}" "${SCENES:=eth hotel univ zara1 zara2}"
arms=(); for sh in $SHARES; do arms+=("still-$sh=--still-share $sh"); done
names=(); for s in $SCENES; do names+=("eth-ucy-$s"); done
ARMS=$(IFS='|'; echo "${arms[*]}") NAMES="${names[*]}" \
  BIN=${BIN:-cache/still-ab} OUT=${OUT:-/tmp/still-ab-out} exec bash "$(dirname "$0")/finetune-ab.sh"
