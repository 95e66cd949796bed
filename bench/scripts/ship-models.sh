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
# IF_BETTER=1 replaces a shipped model only if the run's best validation minADE is
# lower than the shipped one's (both runs must have validated on the same windows).
# A run that fine-tuned the shipped model (`--init-from models/<name>`) keeps its
# history: meta.json's `history` lists the earlier rounds (the trainer writes it; it
# is filled in here from the shipped meta.json where a run predates that), and
# losses.jsonl is the shipped curve up to the shipped checkpoint followed by the
# run's, its epochs, steps and seconds counted on from there. A run that fine-tuned a
# checkpoint from elsewhere gets the same with FIRST_CURVE=<that run's losses.jsonl>.
# The generator's weights are stored in half precision (`kigan convert`; KIGAN names
# the binary, default target/release/kigan): on every shipped model that changed
# minADE and minFDE by under 0.2 % (accuracy.md); HALF=0 keeps full precision.
set -euo pipefail
RUNS=$1; shift
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(synth-vehicles sind-pedestrians sind-ped-from-cq sind-ped-from-cc eth-ucy-eth eth-ucy-hotel eth-ucy-univ eth-ucy-zara1 eth-ucy-zara2)
root=$(cd "$(dirname "$0")/../.." && pwd)
for n in "${names[@]}"; do
  src="$RUNS/$n"
  v=$(cat "$src/best")
  dst="$root/models/$n"
  if [ "${IF_BETTER:-0}" = 1 ] && [ -f "$dst/meta.json" ]; then
    if ! python3 - "$src/$v/meta.json" "$dst/meta.json" <<'PY'
import json, sys
new, old = (json.load(open(p))["val_ade"] for p in sys.argv[1:])
print(f"{sys.argv[2]}: shipped val minADE {old:.4f}, run {new:.4f}")
sys.exit(0 if new < old else 1)
PY
    then echo "models/$n kept"; continue; fi
  fi
  tmp=$(mktemp -d)
  for f in config.json model.mpk model.manifest.json meta.json train.json; do
    cp "$src/$v/$f" "$tmp/"
  done
  # The discriminator where the run kept it (a fine-tuning from a model without one
  # starts a fresh one).
  if [ -f "$src/$v/discriminator.mpk" ]; then
    cp "$src/$v"/discriminator.config.json "$src/$v"/discriminator.mpk "$src/$v"/discriminator.manifest.json "$tmp/"
  fi
  [ -f "$src/losses.jsonl" ] && cp "$src/losses.jsonl" "$tmp/"
  python3 - "$tmp" "$dst" "models/$n" <<'PY'
import json, os, sys
tmp, dst, rel = sys.argv[1:]

def join_curve(prev_path, base):
    # The earlier round's curve up to its checkpoint, then this run's, counted on.
    prev = []
    if os.path.isfile(prev_path):
        prev = [json.loads(l) for l in open(prev_path) if l.strip()]
        prev = [e for e in prev if e["epoch"] <= base["epoch"]]
    new = []
    if os.path.isfile(f"{tmp}/losses.jsonl"):
        new = [json.loads(l) for l in open(f"{tmp}/losses.jsonl") if l.strip()]
    for e in new:
        e["epoch"] += base["epoch"]; e["step"] += base["step"]; e["train_s"] += base["train_s"]
    with open(f"{tmp}/losses.jsonl", "w") as f:
        for e in prev + new:
            f.write(json.dumps(e) + "\n")

m = json.load(open(f"{tmp}/meta.json"))
m["has_optimizer"] = False
cmd = m.get("command") or ""
fine_tuned = f"--init-from {rel}" in cmd or f"--init-from {dst}" in cmd
old_meta = f"{dst}/meta.json"
if fine_tuned and os.path.isfile(old_meta):
    old = json.load(open(old_meta))
    p = old.get("progress", {})
    rounds = old.get("history", []) + [{
        "command": old.get("command"), "data_fingerprint": old["data_fingerprint"],
        "epoch": old["epoch"], "step": old["step"], "train_s": p.get("train_s", 0.0),
        "samples": p.get("samples", 0), "val_ade": old.get("val_ade"),
        "val_fde": old.get("val_fde")}]
    if not m.get("history"):  # a run from before the trainer wrote it
        m["history"] = rounds
    join_curve(f"{dst}/losses.jsonl", m["history"][-1])
first = os.environ.get("FIRST_CURVE")
if first and not fine_tuned and m.get("history"):
    # A run fine-tuned from a checkpoint outside models/: its first round's curve.
    join_curve(first, m["history"][-1])
json.dump(m, open(f"{tmp}/meta.json", "w"), indent=2)
PY
  rm -rf "$dst"; mv "$tmp" "$dst"; chmod 755 "$dst"
  [ "${HALF:-1}" = 1 ] && "${KIGAN:-$root/target/release/kigan}" convert --checkpoint "$dst" --out "$dst" --precision half
  echo "models/$n <- $src/$v ($(du -sh "$dst" | cut -f1))"
done
