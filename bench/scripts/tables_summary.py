#!/usr/bin/env python3
"""The main table of the paper's Tables 2-4 over seeds: per variant the mean +- sample
standard deviation of minADE / minFDE over its seeds, and each variant against CV and
CA on the same test windows, as markdown. The one implementation of that table:
`eval-tables.sh` calls `main_table` on the runs it scored; run as a script it reads
per-run scores from a CSV (variant,seed,ade,fde[,steps],source), for runs whose
checkpoints are gone:

    python3 bench/scripts/tables_summary.py RUNS.csv BASELINES.json
"""
import csv, json, statistics as st, sys

NAMES = {"vap": "KI-GAN (VAP-Net)", "sgan": "Social-GAN pooling", "nopool": "no pooling",
         "no-traffic": "KI-GAN without traffic encoder", "no-motion": "KI-GAN without motion encoder",
         "no-physical": "KI-GAN without physical encoder"}


def ms(xs):
    return f"{st.mean(xs):.4f} ± {st.stdev(xs):.4f}" if len(xs) > 1 else f"{xs[0]:.4f}"


def main_table(rows, base):
    """rows: dicts with variant, seed, ade, fde and optionally steps; base: the
    predictors of a `kigan eval --baseline cv --baseline ca --json` file by name."""
    steps = all(r.get("steps") not in (None, "") for r in rows)
    cols = "| model | seeds |" + (" steps (mean) |" if steps else "")
    out = [cols + " minADE | minFDE | vs CV (ADE / FDE) | vs CA (ADE / FDE) |",
           "| --- | --- |" + (" ---: |" if steps else "") + " --- | --- | --- | --- |"]
    cv, ca = base["CV"], base["CA"]
    for b in (cv, ca):
        out.append(f"| {b['predictor']} | – |" + (" – |" if steps else "")
                   + f" {b['ade']:.4f} | {b['fde']:.4f} | | |")
    pct = lambda m, b: f"{100 * (st.mean(m) / b - 1):+.0f} %"
    for v, name in NAMES.items():
        rs = sorted((r for r in rows if r["variant"] == v), key=lambda r: int(r["seed"]))
        if not rs:
            continue
        a = [float(r["ade"]) for r in rs]; f = [float(r["fde"]) for r in rs]
        mean_steps = f" {st.mean(float(r['steps']) for r in rs):.0f} |" if steps else ""
        out.append(f"| {name} | {','.join(str(r['seed']) for r in rs)} |{mean_steps} {ms(a)} | {ms(f)} | "
                   f"{pct(a, cv['ade'])} / {pct(f, cv['fde'])} | {pct(a, ca['ade'])} / {pct(f, ca['fde'])} |")
    return "\n".join(out)


if __name__ == "__main__":
    rows = list(csv.DictReader(open(sys.argv[1])))
    base = {b["predictor"].split()[0]: b for b in json.load(open(sys.argv[2]))}
    print(main_table(rows, base))
