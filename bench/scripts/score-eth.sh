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
K=${KIGAN:-target/release/kigan}
E=${KIGAN_DATA:-../shared/data}/eth_ucy
declare -A held=([eth]=biwi_eth [hotel]=biwi_hotel [univ]=students00 [zara1]=crowds_zara01 [zara2]=crowds_zara02)
files=(); for f in "$E"/val/*.txt; do case "$(basename "$f")" in ${held[$s]}*) ;; *) files+=("$f") ;; esac; done
for c in "$@"; do
  v=$("$K" eval --checkpoint "$c" --data "${files[@]}" --json 2>/dev/null | python3 -c "import json,sys; d=json.load(sys.stdin); d=d[0] if isinstance(d,list) else d; print(f\"{d['ade']:.4f} / {d['scene_ade']:.4f} ({d['ade']+d['scene_ade']:.4f})\")")
  t=$("$K" eval --checkpoint "$c" --eth-scene "$s" --eth-root "$E" --json 2>/dev/null | python3 -c "import json,sys; d=json.load(sys.stdin); d=d[0] if isinstance(d,list) else d; print(f\"{d['ade']:.3f} / {d['fde']:.3f} | {d['scene_ade']:.3f} / {d['scene_fde']:.3f}\")")
  echo "$s $c | validation $v | held-out $t"
done
