#!/usr/bin/env bash
# Scores ETH/UCY leave-one-out candidates of one scene: on validation (every val/ file
# except the held-out scene's, what the trainer validates on: minADE per agent, per
# scene and their sum, the rule select-eth.sh and `kigan-train --select sum` rank by)
# and on the held-out scene's val/ files (minADE / minFDE per agent, then per scene).
# Choose on the first; the second is the test.
#
#   bash bench/scripts/score-eth.sh SCENE CHECKPOINT...     # SCENE: eth hotel univ zara1 zara2
set -euo pipefail
s=$1; shift
. "$(dirname "$0")/eth-val.sh"
val_files "$s"
for c in "$@"; do
  v=$(eval_json "$c" --data "${files[@]}" | python3 -c "import json,sys; d=json.load(sys.stdin); print(f\"{d['ade']:.4f} / {d['scene_ade']:.4f} ({d['ade']+d['scene_ade']:.4f})\")")
  t=$(eval_json "$c" --eth-scene "$s" --eth-root "$E" | fields '{ade:.3f} / {fde:.3f} | {scene_ade:.3f} / {scene_fde:.3f}')
  echo "$s $c | validation $v | held-out $t"
done
