#!/usr/bin/env bash
# Chooses the served neighbourhood (`--neighbours N`, or all agents) of each shipped
# ETH/UCY leave-one-out model on validation data only — every val/ file except the
# held-out scene's, as select-eth.sh does — by the sum of minADE per agent and per
# scene (K = 20), then scores the held-out scene with all agents and with the choice.
#
#   KIGAN_DATA=../shared/data bash bench/scripts/select-neighbours.sh [N…]   # default: 16 8 4
set -euo pipefail
. "$(dirname "$0")/eth-val.sh"
export KIGAN_DATA=${KIGAN_DATA:-../shared/data}
CHOICES=("all" "${@:-16 8 4}")
# shellcheck disable=SC2206
CHOICES=(${CHOICES[*]})
flag() { [ "$1" = all ] && return; echo "--neighbours $1"; }
for s in eth hotel univ zara1 zara2; do
  val_files "$s"
  line="eth-ucy-$s: validation"
  best=""; best_score=""
  for n in "${CHOICES[@]}"; do
    # shellcheck disable=SC2046
    read -r a sc < <(eval_json "models/eth-ucy-$s" --data "${files[@]}" $(flag "$n") |
      fields '{ade:.4f} {scene_ade:.4f}')
    line+=" $n $a/$sc"
    if [ -z "$best" ] || python3 -c "import sys; sys.exit(0 if $a + $sc < $best_score else 1)"; then
      best=$n; best_score=$(python3 -c "print($a + $sc)")
    fi
  done
  read -r ha hf hs hsf < <(eval_json "models/eth-ucy-$s" --eth-scene "$s" |
    fields '{ade:.4f} {fde:.4f} {scene_ade:.4f} {scene_fde:.4f}')
  # shellcheck disable=SC2046
  read -r ca cf cs csf < <(eval_json "models/eth-ucy-$s" --eth-scene "$s" $(flag "$best") |
    fields '{ade:.4f} {fde:.4f} {scene_ade:.4f} {scene_fde:.4f}')
  echo "$line -> $best; held-out $s all $ha/$hf ($hs/$hsf per scene), $best $ca/$cf ($cs/$csf per scene)"
done
