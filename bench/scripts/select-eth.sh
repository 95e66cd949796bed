#!/usr/bin/env bash
# Chooses between two ETH/UCY leave-one-out models of each scene on validation data
# only: every val/ file except the held-out scene's (what the trainer validates on),
# per agent and per scene (minADE, K = 20). Prints one line a scene with both models'
# scores and the one whose sum of the two is lower; the held-out scene is not read.
#
#   bash bench/scripts/select-eth.sh OLD NEW      # folders holding eth-ucy-<scene>/
set -euo pipefail
OLD=$1; NEW=$2
. "$(dirname "$0")/eth-val.sh"
# minADE per agent and per scene of checkpoint $1 on the files in `files`.
score() { eval_json "$1" --data "${files[@]}" | fields '{ade:.4f} {scene_ade:.4f}'; }
for s in eth hotel univ zara1 zara2; do
  val_files "$s"
  read -r oa os < <(score "$OLD/eth-ucy-$s"); read -r na ns < <(score "$NEW/eth-ucy-$s")
  pick=$(python3 -c "print('new' if $na + $ns < $oa + $os else 'old')")
  echo "eth-ucy-$s: old $oa / $os, new $na / $ns (per agent / per scene) -> $pick"
done
