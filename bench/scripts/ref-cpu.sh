#!/usr/bin/env bash
# kigan's generator forward next to the public PyTorch KI-GAN generator's on this CPU, in
# one run: for each case, the reference's bench_cpu.py (2 threads; "loop" = K forward
# passes as its evaluation does, "tiled" = K copies of the scene in one forward), then
# `kigan-bench infer --device cpu` at the same shape (K samples in one forward), one
# after the other so that both see the same machine state.
#
#   PY=/path/to/python-with-torch OUT=/tmp/ref-cpu bash bench/scripts/ref-cpu.sh
#
# Output: $OUT/ref-cpu.jsonl (reference lines), $OUT/kigan-cpu.jsonl (kigan lines, with
# "load1"); `python3 bench/scripts/ref-table.py --cpu $OUT` prints the table.
# Knobs: CASES ("agents:k" words), POOLS (once every), KIGAN (binary,
# target/release/kigan-bench), REF (../shared/reference/kigan-pytorch), ITERS (the
# reference's timed calls, 10), TILED_MAX (skip the reference's tiled mode above this
# many agents x K, 2560).
set -uo pipefail
PY=${PY:-python3}
KIGAN=${KIGAN:-target/release/kigan-bench}
REF=${REF:-../shared/reference/kigan-pytorch}
OUT=${OUT:-/tmp/ref-cpu-out}
CASES=${CASES:-8:1 32:1 32:20 128:1 128:20}
POOLS=${POOLS:-once every}
ITERS=${ITERS:-10}
TILED_MAX=${TILED_MAX:-2560}
mkdir -p "$OUT"
: > "$OUT/ref-cpu.jsonl"
: > "$OUT/kigan-cpu.jsonl"
load1() { cut -d' ' -f1 /proc/loadavg; }
for pool in $POOLS; do
  for c in $CASES; do
    IFS=: read -r n k <<< "$c"
    modes="loop"; [ "$k" -gt 1 ] && [ $((n * k)) -le "$TILED_MAX" ] && modes="loop tiled"
    for mode in $modes; do
      line=$("$PY" "$REF/bench_cpu.py" "$pool" "$n" "$k" "$mode" "$ITERS" 2> /tmp/ref-cpu.err) ||
        echo "reference $pool $c $mode failed: $(tail -c 300 /tmp/ref-cpu.err)"
      [ -n "$line" ] && echo "${line%\}}, \"load1\": $(load1)}" >> "$OUT/ref-cpu.jsonl"
    done
    line=$("$KIGAN" infer --device cpu --agents "$n" --k "$k" --pool "$pool" --iters 30 \
      --warmup 3 --budget-s 20 --malloc-tune --json 2> /tmp/kigan-cpu.err) ||
      echo "kigan $pool $c failed: $(tail -c 300 /tmp/kigan-cpu.err)"
    [ -n "$line" ] && echo "${line%\}},\"load1\":$(load1)}" >> "$OUT/kigan-cpu.jsonl"
    echo "$(date +%T) $pool $c done"
  done
done
