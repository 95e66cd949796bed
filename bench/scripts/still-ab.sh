#!/usr/bin/env bash
# A/B of the stillness augmentation (`kigan-train --still-share`) on ETH/UCY in one
# device call (its CPU cores, one thread a run): every shipped leave-one-out model goes
# on from its weights (noise scale set back to 1, fresh optimizers) with its own recipe
# for MIN minutes, once per share in SHARES, side by side, same seed. Every run's best
# checkpoint (no optimizer state), summary and log come back in $OUT/runs.tar.xz.
# VAL: validation windows per check for every run (default: each recipe's own; 0 = all,
# which costs recipes with many validation windows most of their time).
#
#   # here: cargo build --release -p kigan-trainer --bins; strip + xz kigan-train into BIN
#   BIN=cache/still-ab DATA=cache/devdata OUT=$OUT bash bench/scripts/still-ab.sh
set -uo pipefail
: "${BIN:=cache/still-ab}" "${DATA:=cache/devdata}" "${OUT:=/tmp/still-ab-out}" "${MIN:=8}"
: "${SHARES:=0 0.5}" "${SCENES:=eth hotel univ zara1 zara2}" "${RATES:=--lr-g 2.5e-4 --lr-d 1.25e-4}"
W=$(mktemp -d); mkdir -p "$W/bin" "$W/init" "$W/runs" "$OUT"
if ls "$BIN"/*.tar.xz > /dev/null 2>&1; then
  for f in "$BIN"/*.tar.xz; do tar -C "$W/bin" -xJf "$f"; done
else
  cp "$BIN"/kigan-train "$W/bin/"
fi
nproc > "$W/runs/nproc.txt"
for s in $SCENES; do
  cp -r "models/eth-ucy-$s" "$W/init/"
  bash bench/scripts/set-noise-scale.sh "$W/init/eth-ucy-$s" 1 > /dev/null
  # The shipped model's own recipe, less its budget, output and early stop.
  recipe=$(python3 - "models/eth-ucy-$s/meta.json" <<'PY'
import json, sys, shlex
a = shlex.split(json.load(open(sys.argv[1]))["command"])[1:]
out, skip = [], {"--out": 1, "--max-steps": 1, "--max-minutes": 1, "--early-stop": 1, "--eth-root": 1}
i = 0
while i < len(a):
    if a[i] in skip:
        i += 1 + skip[a[i]]
        continue
    out.append(a[i]); i += 1
print(shlex.join(out))
PY
)
  for sh in $SHARES; do
    name="$s-still-$sh"
    # shellcheck disable=SC2086
    RAYON_NUM_THREADS=1 "$W/bin/kigan-train" $recipe --eth-root "$DATA/eth_ucy" \
      --init-from "$W/init/eth-ucy-$s" $RATES --seed 7 --still-share "$sh" \
      ${VAL:+--val-windows "$VAL"} --max-minutes "$MIN" --out "$W/runs/$name" > "$W/runs/$name.json" 2> "$W/runs/$name.log" &
  done
done
wait
# The best checkpoint of each run, without optimizer state.
for d in "$W"/runs/*/; do
  b=$(cat "$d/best" 2>/dev/null) || continue
  find "$d" -mindepth 1 -maxdepth 1 -type d ! -name "$b" -exec rm -rf {} +
  rm -f "$d/$b"/optim_*.mpk "$d/$b"/discriminator*.mpk
done
tar -C "$W" -cf - runs | xz -1 -T0 > "$OUT/runs.tar.xz"
for f in "$W"/runs/*.json; do echo "$(basename "$f"): $(python3 -c "import json,sys;d=json.load(open(sys.argv[1]));print(d['steps'],'steps best',d.get('best_score'),'val_ade',d.get('best_val_ade'))" "$f" 2>&1 | tail -1)"; done
