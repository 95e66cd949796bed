#!/usr/bin/env python3
"""Markdown table of `kigan-bench infer --json` lines (one JSON object per line).

    python3 bench/scripts/infer-table.py FILE.jsonl [FILE.jsonl ...]

Columns: file label, matmul precision, agents, K, pool, agreement (max rel, max abs in m,
within 1e-4), p50 and p99 ms. Lines that are not JSON (a crashed case) are skipped.
"""
import json
import os
import sys

print("| run | matmul | agents | K | pool | agree max rel | max abs (m) | ≤ 1e-4 | p50 ms | p99 ms |")
print("| --- | --- | ---: | ---: | --- | ---: | ---: | --- | ---: | ---: |")
for path in sys.argv[1:]:
    label = os.path.basename(path).removesuffix(".jsonl")
    with open(path) as f:
        for line in f:
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            rel = d.get("agree_max_rel")
            ab = d.get("agree_max_abs_m")
            ok = "—" if rel is None else ("yes" if rel <= 1e-4 else "**no**")
            fmt = lambda v: "—" if v is None else f"{v:.1e}"
            print(f"| {label} | {d.get('matmul', '?')} | {d['agents']} | {d['k']} | {d['pool']} | "
                  f"{fmt(rel)} | {fmt(ab)} | {ok} | {d['p50_ms']:.1f} | {d['p99_ms']:.1f} |")
