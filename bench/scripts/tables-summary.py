#!/usr/bin/env python3
"""Tables 2-4 over seeds from a CSV of per-run scores (one row per variant and seed:
variant,seed,ade,fde,source) and the CV/CA scores of the same test windows (a
`kigan eval --baseline cv --baseline ca --json` file): mean +- sample standard
deviation per variant, and each variant against CV and CA, as markdown.

    python3 bench/scripts/tables-summary.py RUNS.csv BASELINES.json
"""
import csv, json, statistics as st, sys

rows = list(csv.DictReader(open(sys.argv[1])))
base = {b["predictor"].split()[0]: b for b in json.load(open(sys.argv[2]))}
names = {"vap": "KI-GAN (VAP-Net)", "sgan": "Social-GAN pooling", "nopool": "no pooling",
         "no-traffic": "KI-GAN without traffic encoder", "no-motion": "KI-GAN without motion encoder",
         "no-physical": "KI-GAN without physical encoder"}
def ms(xs):
    return f"{st.mean(xs):.4f} ± {st.stdev(xs):.4f}" if len(xs) > 1 else f"{xs[0]:.4f}"
print("| model | seeds | minADE | minFDE | vs CV (ADE / FDE) | vs CA (ADE / FDE) |")
print("| --- | --- | --- | --- | --- | --- |")
for b in ("CV", "CA"):
    print(f"| {b} | – | {base[b]['ade']:.4f} | {base[b]['fde']:.4f} | | |")
for v, name in names.items():
    rs = sorted((r for r in rows if r["variant"] == v), key=lambda r: int(r["seed"]))
    if not rs:
        continue
    a = [float(r["ade"]) for r in rs]; f = [float(r["fde"]) for r in rs]
    pct = lambda m, b: f"{100 * (st.mean(m) / b - 1):+.0f} %"
    cv, ca = base["CV"], base["CA"]
    print(f"| {name} | {','.join(r['seed'] for r in rs)} | {ms(a)} | {ms(f)} | "
          f"{pct(a, cv['ade'])} / {pct(f, cv['fde'])} | {pct(a, ca['ade'])} / {pct(f, ca['fde'])} |")
