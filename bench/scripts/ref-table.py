#!/usr/bin/env python3
"""The side-by-side table of bench/scripts/ref-gpu.sh's output folder(s): per case
(scenes x agents, K, pooling), the reference's p50 in both modes, kigan's p50 per
binary and matmul precision, its launches per call, and the reference's better mode
over kigan's exact p50 (the issue's target: >= 3x).

usage: ref-table.py OUT_DIR [OUT_DIR ...]
       ref-table.py --cpu OUT_DIR   (bench/scripts/ref-cpu.sh's output: the CPU table)
"""
import json
import sys
from pathlib import Path


def rows(path):
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("{"):
            out.append(json.loads(line))
    return out


def label(r):
    """A binary's name, with its --kernels choice where it has the flag."""
    return r["bin"] + (f":{r['kernels']}" if r.get("kernels") else "")


def main(dirs):
    ref, kig, lau, gpus, agree = {}, {}, {}, set(), {}
    for d in map(Path, dirs):
        if (d / "gpu.txt").exists():
            gpus.add((d / "gpu.txt").read_text().strip())
        for r in rows(d / "ref-gpu.jsonl"):
            if "p50_ms" not in r:
                continue
            pool = r["pool"] if isinstance(r["pool"], str) else ("every" if r["pool"] else "once")
            ref[(r["scenes"], r["agents"], r["k"], pool, r["mode"])] = r["p50_ms"]
        for r in rows(d / "kigan-gpu.jsonl"):
            key = (r["scenes"], r["agents"], r["k"], r["pool"], label(r), r["matmul"])
            kig[key] = r["p50_ms"]
            if r.get("agree_max_rel") is not None:
                agree.setdefault(label(r) + " " + r["matmul"], []).append(r["agree_max_rel"])
        for r in rows(d / "launches.jsonl"):
            lau[(r["scenes"], r["agents"], r["k"], r["pool"], label(r))] = r["launches_per_call"]
    bins = sorted({k[4] for k in kig} | {k[4] for k in lau})
    mms = [m for m in ("exact", "native") if any(k[5] == m for k in kig)]
    cases = sorted({k[:4] for k in kig} | {k[:4] for k in ref if k[4] == "loop"},
                   key=lambda c: (c[3] != "once", c[0], c[1], c[2]))
    print("GPU: " + "; ".join(sorted(gpus)))
    head = ["scenes x agents", "K", "pool", "ref loop", "ref tiled"]
    for b in bins:
        head += [f"{b} {m}" for m in mms] + [f"{b} launches"]
    head += [f"ref best / {b} exact" for b in bins]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join([" --- "] * 3 + [" ---: "] * (len(head) - 3)) + "|")
    f = lambda v, p=2: "–" if v is None else f"{v:.{p}f}"
    for c in cases:
        s, n, k, pool = c
        loop, tiled = ref.get(c + ("loop",)), ref.get(c + ("tiled",))
        best = min([v for v in (loop, tiled) if v is not None], default=None)
        cells = [f"{s} x {n}", str(k), pool, f(loop), f(tiled)]
        for b in bins:
            cells += [f(kig.get(c + (b, m))) for m in mms]
            cells.append(f(lau.get(c + (b,)), 0))
        for b in bins:
            mine = kig.get(c + (b, "exact"))
            cells.append("–" if best is None or mine is None else f"{best / mine:.2f}x")
        print("| " + " | ".join(cells) + " |")
    for name, v in sorted(agree.items()):
        print(f"\nagreement with ndarray, {name}: max relative difference {max(v):.1e} over {len(v)} cases"
              f" ({'all' if max(v) <= 1e-4 else 'not all'} within 1e-4)")


def cpu(d):
    """The CPU table: per case, the reference's p50 (loop, tiled) and kigan's, and
    the reference over kigan (the issue's targets: >= 1x against the better mode at
    every shape, >= 10x against tiled at 32 agents, K = 20)."""
    d = Path(d)
    ref, kig, loads = {}, {}, []
    for r in rows(d / "ref-cpu.jsonl"):
        ref[(r["agents"], r["k"], r["pool"], r["mode"])] = r["p50_ms"]
        loads.append(r.get("load1"))
        torch = r.get("torch")
    for r in rows(d / "kigan-cpu.jsonl"):
        kig[(r["agents"], r["k"], r["pool"])] = r
        loads.append(r.get("load1"))
    print(f"torch {torch}; 1-minute load average {min(loads)}..{max(loads)}")
    print("| agents | K | pool | ref loop | ref tiled | kigan | kigan process CPU | ref best / kigan | ref tiled / kigan |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    f = lambda v: "–" if v is None else f"{v:.2f}"
    for (n, k, pool), r in sorted(kig.items(), key=lambda x: (x[0][2] != "once", x[0][0], x[0][1])):
        loop, tiled = ref.get((n, k, pool, "loop")), ref.get((n, k, pool, "tiled"))
        best = min([v for v in (loop, tiled) if v is not None], default=None)
        mine = r["p50_ms"]
        ratio = lambda v: "–" if v is None else f"{v / mine:.2f}x"
        print(f"| {n} | {k} | {pool} | {f(loop)} | {f(tiled)} | {f(mine)} | "
              f"{f(r.get('process_cpu_p50_ms'))} | {ratio(best)} | {ratio(tiled)} |")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--cpu"]:
        cpu(sys.argv[2] if len(sys.argv) > 2 else ".")
    else:
        main(sys.argv[1:] or ["."])
