#!/usr/bin/env bash
# Copies the best checkpoint of each trained run into models/<name>/ (what the
# repository ships): weights and configs of the generator and discriminator,
# meta.json (command, data fingerprint, epochs, validation scores; has_optimizer set
# to false) and the run's losses.jsonl — no optimizer state.
#
#   bash bench/scripts/ship-models.sh RUNS [NAME...]
#
# RUNS holds one checkpoint directory per run (as bench/scripts/train-recipes.sh
# writes them, unpacked from best.tar.xz); NAME defaults to every shipped model.
set -euo pipefail
RUNS=$1; shift
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(synth-vehicles sind-pedestrians eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2)
root=$(cd "$(dirname "$0")/../.." && pwd)
for n in "${names[@]}"; do
  src="$RUNS/$n"
  v=$(cat "$src/best")
  dst="$root/models/$n"
  rm -rf "$dst"; mkdir -p "$dst"
  for f in config.json model.mpk model.manifest.json discriminator.config.json \
           discriminator.mpk discriminator.manifest.json meta.json train.json; do
    cp "$src/$v/$f" "$dst/"
  done
  [ -f "$src/losses.jsonl" ] && cp "$src/losses.jsonl" "$dst/"
  python3 - "$dst/meta.json" <<'PY'
import json, sys
p = sys.argv[1]
m = json.load(open(p))
m["has_optimizer"] = False
json.dump(m, open(p, "w"), indent=2)
PY
  echo "models/$n <- $src/$v ($(du -sh "$dst" | cut -f1))"
done
