#!/usr/bin/env bash
# Scores the runs of `train-recipes.sh tables` on a test recording and prints the
# paper's Tables 2-4 as markdown: per variant the mean ± sample standard deviation over
# its seeds of minADE / minFDE (K = 20, per agent), with CV and CA on the same windows,
# then the per-phase, per-class and per-manoeuvre breakdown of VAP-Net against CV and
# CA, with the other variants scored beside it (the manoeuvre rows only where the
# cached scores have them).
#
#   bash bench/scripts/eval-tables.sh RUNS TEST [PRED]
#
# RUNS holds tab-<variant>-<seed>/ checkpoint folders (their `best` is scored), TEST a
# generated recording that none of them trained on (e.g. the drone seed 2), PRED the
# predicted frames they were trained for (12). Scores are cached as RUNS/eval/*.json.
# POINTER=latest scores each run's last checkpoint instead of its best (a fixed budget
# of steps, where every run is scored where its budget ended).
set -euo pipefail
R=$1; T=$2; P=${3:-12}
K=${KIGAN:-target/release/kigan}
mkdir -p "$R/eval"
[ -f "$R/eval/baselines.json" ] ||
  "$K" eval --baseline cv --baseline ca --data "$T" --pred "$P" --json --breakdown 2>/dev/null > "$R/eval/baselines.json"
for d in "$R"/tab-*/; do
  n=$(basename "$d")
  ptr=${POINTER:-best}
  [ -f "$d/$ptr" ] || { echo "$n: no $ptr checkpoint, skipped" >&2; continue; }
  [ -f "$R/eval/$n.json" ] ||
    "$K" eval --checkpoint "$d$(cat "$d/$ptr")" --data "$T" --pred "$P" --json --breakdown 2>/dev/null > "$R/eval/$n.json"
done
python3 - "$R" "$(dirname "$0")" <<'PY'
import json, glob, os, statistics as st, sys
r = sys.argv[1]
sys.path.insert(0, sys.argv[2])
from tables_summary import main_table, NAMES
def rows(path):
    # kigan eval --json: one object, or an array of them (one per predictor).
    x = json.load(open(path))
    return x if isinstance(x, list) else [x]
base = {x["predictor"].split()[0]: x for x in rows(f"{r}/eval/baselines.json")}
runs = {}
for f in sorted(glob.glob(f"{r}/eval/tab-*.json")):
    n = os.path.basename(f)[4:-5]
    v, seed = n.rsplit("-", 1)
    summ = json.load(open(f"{r}/tab-{n}.json"))
    runs.setdefault(v, []).append((seed, rows(f)[0], summ))
print(main_table([{"variant": v, "seed": seed, "ade": e["ade"], "fde": e["fde"], "steps": s["steps"]}
                  for v, xs in runs.items() for seed, e, s in xs], base))
cv, ca = base["CV"], base["CA"]
# The breakdown: VAP-Net against CA, and beside it every other variant scored (mean of
# its seeds), so that e.g. the traffic encoder's share shows where the phase matters.
others = [v for v in NAMES if v != "vap" and v in runs]
def mean_of(v, key, g):
    k = [x[1][key][g] for x in runs[v] if g in x[1].get(key, {})]
    return (st.mean(x["ade"] for x in k), st.mean(x["fde"] for x in k)) if k else None
if "vap" in runs:
    for key, title in (("by_phase", "phase"), ("by_class", "class"), ("by_manoeuvre", "manoeuvre")):
        if not cv.get(key):
            continue
        extra = "".join(f" {NAMES[v].removeprefix('KI-GAN ')} |" for v in others)
        print(f"\n| {title} | agents | CV minADE / minFDE | CA | KI-GAN (VAP-Net), mean of seeds | vs CA (ADE / FDE) |{extra}")
        print("| --- | ---: | --- | --- | --- | --- |" + " --- |" * len(others))
        for g, c in cv[key].items():
            m = mean_of("vap", key, g)
            if m is None:
                continue
            ka, kf = m
            a2 = ca[key][g]
            cols = ""
            for v in others:
                o = mean_of(v, key, g)
                cols += f" {o[0]:.3f} / {o[1]:.3f} |" if o else " – |"
            print(f"| {g} | {c['agents']} | {c['ade']:.3f} / {c['fde']:.3f} | {a2['ade']:.3f} / {a2['fde']:.3f} | "
                  f"{ka:.3f} / {kf:.3f} | {100 * (ka / a2['ade'] - 1):+.0f} % / {100 * (kf / a2['fde'] - 1):+.0f} % |{cols}")
PY
