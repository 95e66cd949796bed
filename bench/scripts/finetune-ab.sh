#!/usr/bin/env bash
# A/B of trainer switches by fine-tuning shipped models, in one device call (its CPU
# cores, one thread a run): every model in NAMES goes on from its weights (noise scale
# set back to 1, fresh optimizers, RATES) with its own recipe (the command in its
# meta.json, less its budget, output, device and rates, data paths pointed into DATA)
# for MIN minutes, once per arm of ARMS, side by side, same seed. Every run's best
# checkpoint (no optimizer state), summary and log come back in $OUT/runs.tar.xz.
#
#   # here: cargo build --release -p kigan-trainer --bins; strip + xz kigan-train into BIN
#   BIN=cache/ab-bin DATA=cache/devdata OUT=$OUT ARMS="base=|cv=--cv-sample" bash bench/scripts/finetune-ab.sh
#
# ARMS: `name=args` pairs split by `|` (a run is <model>-<name>); NAMES: models/ folder
# names (default the five ETH/UCY ones); VAL: validation windows per check for every
# run (default: each recipe's own; 0 = all).
set -uo pipefail
: "${BIN:=cache/ab-bin}" "${DATA:=cache/devdata}" "${OUT:=/tmp/finetune-ab-out}" "${MIN:=8}"
: "${NAMES:=eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2}"
: "${RATES:=--lr-g 2.5e-4 --lr-d 1.25e-4}" "${ARMS:=base=}" "${SEED:=7}"
W=$(mktemp -d); mkdir -p "$W/bin" "$W/init" "$W/runs" "$OUT"
if ls "$BIN"/*.tar.xz > /dev/null 2>&1; then
  for f in "$BIN"/*.tar.xz; do tar -C "$W/bin" -xJf "$f"; done
else
  cp "$BIN"/kigan-train "$W/bin/"
fi
nproc > "$W/runs/nproc.txt"
IFS='|' read -r -a arms <<< "$ARMS"
for m in $NAMES; do
  cp -r "models/$m" "$W/init/"
  bash bench/scripts/set-noise-scale.sh "$W/init/$m" 1 > /dev/null
  # The shipped model's own recipe, less what this A/B sets, data paths into DATA.
  recipe=$(python3 - "models/$m/meta.json" "$DATA" <<'PY'
import json, os, shlex, sys
a = shlex.split(json.load(open(sys.argv[1]))["command"])[1:]
data = sys.argv[2]
skip = {"--out": 1, "--max-steps": 1, "--max-minutes": 1, "--early-stop": 1, "--eth-root": 1,
        "--init-from": 1, "--device": 1, "--lr-g": 1, "--lr-d": 1, "--config": 1, "--resume": 0}
out, i = [], 0
while i < len(a):
    if a[i] in skip:
        i += 1 + skip[a[i]]
        continue
    v = a[i]
    if "/sind/" in v:
        v = os.path.join(data, "sind", os.path.basename(v))
    elif "/synth/" in v or "data-synth/" in v:
        v = os.path.join(data, "synth", os.path.basename(v))
    out.append(v); i += 1
if "--eth-scene" in out:
    out += ["--eth-root", os.path.join(data, "eth_ucy")]
print(shlex.join(out))
PY
)
  for arm in "${arms[@]}"; do
    name="$m-${arm%%=*}"
    # shellcheck disable=SC2086
    RAYON_NUM_THREADS=1 "$W/bin/kigan-train" $recipe --device cpu --init-from "$W/init/$m" \
      $RATES --seed "$SEED" ${arm#*=} ${VAL:+--val-windows "$VAL"} --max-minutes "$MIN" \
      --out "$W/runs/$name" > "$W/runs/$name.json" 2> "$W/runs/$name.log" &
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
