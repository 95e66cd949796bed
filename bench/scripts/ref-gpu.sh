#!/usr/bin/env bash
# kigan's generator forward next to the public PyTorch KI-GAN generator's, on the same
# GPU in the same device call: the reference's own bench_gpu.py (every case, K passes
# "loop" and K copies in one batch "tiled"), then `kigan-bench infer` at the same shapes
# (K samples in one forward, as the infer stage runs it) for each binary and matmul
# precision, then the kernel launches per call (separate runs: the launch log costs
# host time). Run on the device machine, with the reference folder carried along:
#
#   BINS="gpu-bins/before gpu-bins/after" REF=ref OUT=$OUT bash bench/scripts/ref-gpu.sh
#
# Each BINS folder holds a cuda build of `kigan-bench` (or a .tar.xz of one); its
# name labels its rows. Output under $OUT: gpu.txt, ref-gpu.jsonl (one line per
# reference case), kigan-gpu.jsonl (one line per kigan case, with "bin"), launches.jsonl
# and launches-<bin>-<case>.txt (kernel names by count over the logged calls);
# `python3 bench/scripts/ref-table.py $OUT` prints the table.
#
# Knobs: CASES ("scenes:agents:k" words, default the reference's six), POOLS
# (once every), MATMULS (exact native), KERNELS (`--kernels` values for binaries
# that have the flag: all none lstm matmul; default "all none"), LAUNCH_CASES
# (default: CASES; none: no launch counts), AGREE_CASES (cases also checked against ndarray with --agree,
# default "1:8:1 1:32:20 64:16:1": the CPU side of a large case takes minutes), REF_S (the reference's time limit, 420 s), CASE_S (one kigan
# case's, 60 s), SKIP_REF=1.
set -uo pipefail
BINS=${BINS:-gpu-bins}
REF=${REF:-ref}
OUT=${OUT:-/tmp/ref-gpu-out}
CASES=${CASES:-1:8:1 1:32:1 1:32:20 1:128:1 1:128:20 64:16:1}
POOLS=${POOLS:-once every}
MATMULS=${MATMULS:-exact native}
KERNELS=${KERNELS:-all none}
AGREE_CASES=${AGREE_CASES:-1:8:1 1:32:20 64:16:1}
LAUNCH_CASES=${LAUNCH_CASES:-$CASES}
[ "$LAUNCH_CASES" = none ] && LAUNCH_CASES=""
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>&1
echo "$(date +%T) $(cat "$OUT/gpu.txt")"
for b in $BINS; do
  for f in "$b"/*.tar.xz; do [ -f "$f" ] && tar -C "$b" -xJf "$f"; done
done

if [ "${SKIP_REF:-0}" != 1 ]; then
  echo "$(date +%T) reference (bench_gpu.py)"
  timeout "${REF_S:-420}" python3 "$REF/bench_gpu.py" > "$OUT/ref-gpu.jsonl" 2> "$OUT/ref-gpu.err" ||
    echo "reference exit $?"
fi

label() { basename "$1"; }
# The --kernels values a binary takes (none: it predates the flag).
kernel_words() { if "$1/kigan-bench" infer --help | grep -q -- '--kernels'; then echo "$KERNELS"; else echo "-"; fi; }
: > "$OUT/kigan-gpu.jsonl"
for pool in $POOLS; do
  for c in $CASES; do
    IFS=: read -r s n k <<< "$c"
    agree=(); case " $AGREE_CASES " in *" $c "*) agree=(--agree) ;; esac
    for b in $BINS; do
      for kw in $(kernel_words "$b"); do
        kflag=(); [ "$kw" != - ] && kflag=(--kernels "$kw")
        for mm in $MATMULS; do
          line=$(timeout "${CASE_S:-60}" "$b/kigan-bench" infer --device cuda --matmul "$mm" --scenes "$s" \
            --agents "$n" --k "$k" --pool "$pool" --iters 30 --warmup 5 --budget-s 3 "${kflag[@]}" "${agree[@]}" \
            --json 2> /tmp/kb.err)
          rc=$?
          # --agree exits 1 after printing when CUDA and ndarray differ by more than 1e-4.
          if [ -n "$line" ]; then
            echo "${line%\}},\"bin\":\"$(label "$b")\",\"rc\":$rc}" >> "$OUT/kigan-gpu.jsonl"
          else
            echo "kigan $(label "$b") $kw $mm $pool $c exit $rc: $(tail -c 300 /tmp/kb.err)"
          fi
        done
      done
    done
    echo "$(date +%T) $pool $c done"
  done
done

: > "$OUT/launches.jsonl"
for pool in $POOLS; do
  for c in $LAUNCH_CASES; do
    IFS=: read -r s n k <<< "$c"
    for b in $BINS; do
      grep -q -- '--launch-log' <("$b/kigan-bench" infer --help) || continue
      for kw in $(kernel_words "$b"); do
        kflag=(); [ "$kw" != - ] && kflag=(--kernels "$kw")
        log=/tmp/launch-$$.log
        line=$(timeout "${CASE_S:-60}" "$b/kigan-bench" infer --device cuda --matmul exact --scenes "$s" \
          --agents "$n" --k "$k" --pool "$pool" --iters 4 --warmup 2 "${kflag[@]}" --launch-log "$log" \
          --json 2> /tmp/kb.err)
        rc=$?
        if [ $rc = 0 ]; then
          echo "${line%\}},\"bin\":\"$(label "$b")\"}" >> "$OUT/launches.jsonl"
          # Kernel names over all 6 logged calls (2 warm-up + 4 timed), most launched first.
          grep '^Executing' "$log" | sed 's/^Executing //' | sort | uniq -c | sort -rn \
            > "$OUT/launches-$(label "$b")-$kw-$pool-${c//:/x}.txt"
        else
          echo "launches $(label "$b") $kw $pool $c exit $rc: $(tail -c 300 /tmp/kb.err)"
        fi
        rm -f "$log"
      done
    done
  done
done
echo "$(date +%T) done"
