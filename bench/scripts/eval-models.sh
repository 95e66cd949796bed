#!/usr/bin/env bash
# Scores trained models against CV and CA on data none of them trained on, on the
# CPU, and prints the markdown tables of bench/results/accuracy.md.
#
#   bash bench/scripts/eval-models.sh [MODELS]      # default: models/
#
# synth-vehicles: the generated test seed 2 (5 min) with the drone realism profile it
# was trained on (the main job's serving recording), and the idealised seed 2;
# sind-pedestrians: each city recording's last 20 % is not in the file list of kigan
# eval, so it is scored on both whole recordings (mostly training data: a fit check)
# and, when MODELS holds sind-ped-from-cq / -cc, across cities;
# eth-ucy-X: the held-out scene's files.
set -euo pipefail
M=${1:-models}
K=${KIGAN:-target/release/kigan}
D=${KIGAN_DATA:-../shared/data}
C=${KIGAN_CACHE:-cache}
S2="$C/data-synth/s2"
D2="$C/data-synth/drone-s2"
[ -d "$S2" ] || "$K" synth --out "$S2" --seed 2 --minutes 5 >/dev/null
[ -d "$D2" ] || "$K" synth --out "$D2" --seed 2 --minutes 5 --realism drone >/dev/null
ev() { "$K" eval --baseline cv --baseline ca "$@" 2>/dev/null | grep '^|' ; }
echo "### synth-vehicles on the drone test seed 2"
ev --checkpoint "$M/synth-vehicles" --data "$D2" --breakdown
echo "### synth-vehicles on the idealised test seed 2"
ev --checkpoint "$M/synth-vehicles" --data "$S2"
for pair in "sind-ped-from-cq changchun_pudong_507_009" "sind-ped-from-cc chongqing_6_22_NR_1"; do
  set -- $pair
  [ -d "$M/$1" ] && { echo "### $1 on $2"; ev --checkpoint "$M/$1" --data "$D/sind/$2"; }
done
for s in eth hotel univ zara1 zara2; do
  echo "### eth-ucy-$s on its held-out scene"
  ev --checkpoint "$M/eth-ucy-$s" --eth-scene $s --eth-root "$D/eth_ucy"
done
