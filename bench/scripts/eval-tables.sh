#!/usr/bin/env bash
# Scores the runs of `train-recipes.sh tables` on a test recording and prints the
# paper's Tables 2-4 as markdown: per variant the mean ± sample standard deviation over
# its seeds of minADE / minFDE (K = 20, per agent), with CV and CA on the same windows,
# then the per-phase, per-class and per-manoeuvre breakdown of VAP-Net against CV and
# CA (the manoeuvre rows only where the cached scores have them).
#
#   bash bench/scripts/eval-tables.sh RUNS TEST [PRED]
#
# RUNS holds tab-<variant>-<seed>/ checkpoint folders (their `best` is scored), TEST a
# generated recording that none of them trained on (e.g. the drone seed 2), PRED the
# predicted frames they were trained for (12). Scores are cached as RUNS/eval/*.json.
set -euo pipefail
R=$1; T=$2; P=${3:-12}
K=${KIGAN:-target/release/kigan}
mkdir -p "$R/eval"
[ -f "$R/eval/baselines.json" ] ||
  "$K" eval --baseline cv --baseline ca --data "$T" --pred "$P" --json --breakdown 2>/dev/null > "$R/eval/baselines.json"
for d in "$R"/tab-*/; do
  n=$(basename "$d")
  [ -f "$d/best" ] || { echo "$n: no best checkpoint, skipped" >&2; continue; }
  [ -f "$R/eval/$n.json" ] ||
    "$K" eval --checkpoint "$d$(cat "$d/best")" --data "$T" --pred "$P" --json --breakdown 2>/dev/null > "$R/eval/$n.json"
done
python3 - "$R" <<'PY'
import json, glob, os, statistics as st, sys
r = sys.argv[1]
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
def ms(xs):
    return f"{st.mean(xs):.4f} ± {st.stdev(xs):.4f}" if len(xs) > 1 else f"{xs[0]:.4f}"
names = {"vap": "KI-GAN (VAP-Net)", "sgan": "Social-GAN pooling", "nopool": "no pooling",
         "no-traffic": "KI-GAN without traffic encoder", "no-motion": "KI-GAN without motion encoder",
         "no-physical": "KI-GAN without physical encoder"}
print("| model | seeds | steps (mean) | minADE | minFDE | vs CV (ADE / FDE) | vs CA (ADE / FDE) |")
print("| --- | --- | ---: | --- | --- | --- | --- |")
cv, ca = base["CV"], base["CA"]
for b in (cv, ca):
    print(f"| {b['predictor']} | – | – | {b['ade']:.4f} | {b['fde']:.4f} | | |")
for v in ["vap", "sgan", "nopool", "no-traffic", "no-motion", "no-physical"]:
    if v not in runs:
        continue
    xs = runs[v]
    a = [x[1]["ade"] for x in xs]; f = [x[1]["fde"] for x in xs]
    steps = st.mean(x[2]["steps"] for x in xs)
    pct = lambda m, b: f"{100 * (st.mean(m) / b - 1):+.0f} %"
    print(f"| {names[v]} | {','.join(x[0] for x in xs)} | {steps:.0f} | {ms(a)} | {ms(f)} | "
          f"{pct(a, cv['ade'])} / {pct(f, cv['fde'])} | {pct(a, ca['ade'])} / {pct(f, ca['fde'])} |")
if "vap" in runs:
    for key, title in (("by_phase", "phase"), ("by_class", "class"), ("by_manoeuvre", "manoeuvre")):
        if not cv.get(key):
            continue
        print(f"\n| {title} | agents | CV minADE / minFDE | CA | KI-GAN (VAP-Net), mean of seeds | vs CA (ADE / FDE) |")
        print("| --- | ---: | --- | --- | --- | --- |")
        for g, c in cv[key].items():
            k = [x[1][key][g] for x in runs["vap"] if g in x[1].get(key, {})]
            if not k:
                continue
            ka = st.mean(x["ade"] for x in k); kf = st.mean(x["fde"] for x in k)
            a2 = ca[key][g]
            print(f"| {g} | {c['agents']} | {c['ade']:.3f} / {c['fde']:.3f} | {a2['ade']:.3f} / {a2['fde']:.3f} | "
                  f"{ka:.3f} / {kf:.3f} | {100 * (ka / a2['ade'] - 1):+.0f} % / {100 * (kf / a2['fde'] - 1):+.0f} % |")
PY
