#!/usr/bin/env bash
# One device call's share of a training campaign that needs more than one call (a call
# may run 10 minutes; the campaign runs 25): the GPU recipes train on the card while
# the paper's Tables runs train on the machine's other CPU cores, one thread each, in
# the two rounds of `accuracy.md` (1,200 steps at the trainer's rates, then 300 steps
# at a tenth of them from the first round's best checkpoint). Every trainer stops at
# the call's deadline with a checkpoint (`--max-minutes`); the state is packed into
# $OUT and the next call, given those tarballs in SEED, resumes every run exactly
# (`--resume` is exact mid-epoch).
#
#   BIN=cache/gpu-train DATA=cache/devdata SEED=cache/gpu-seed TRAIN_S=500 \
#     GPU_NAMES="synth-vehicles synth-vehicles-p18" TAB12="tab-vap-3 …" TAB18="tab-vap-1 …" \
#     bash bench/scripts/gpu-rounds.sh
#
# GPU_NAMES are train-recipes.sh recipes with its defaults (medium model, batch 64);
# TAB12 / TAB18 are its `tab-<variant>-<seed>` runs on 12 / 18 predicted frames;
# TAB12_CUDA more 12/12 runs of the same two rounds that train on the card instead of a
# CPU thread (same steps, batch and rates; several share the card).
# TAB12_BASE is the 12/12 runs' recipe (synth-vehicles: the drone data; synth-smooth: the
# idealised recordings, generated here when it is set), TAB18_BASE the 12/18 runs'
# (synth-vehicles-p18 or synth-smooth-p18); TAB18_CUDA are more 12/18 runs on the card. SHORT12 are more 12/12
# `tab-<variant>-<seed>` runs of TAB12_BASE trained for SHORT_STEPS (320) steps only,
# the early-training Tables, with no finishing round.
# PACK_STATE=0 leaves the state unpacked in WORK (a local run that goes on from it).
# TRAIN_S is how long this call trains, in seconds; R1_STEPS / R2_STEPS the two rounds'
# budgets (1,200 / 300). GPU_FINISH_MIN > 0 ends the GPU recipes' round that many
# minutes early and spends them on train-recipes.sh's finishing round (<name>-fin, from
# the best checkpoint at a tenth of the rates). Each Tables run gets one CPU thread
# (two ran no faster). State lives under WORK (kept on a warm machine; unpacked from
# SEED on a fresh one).
set -uo pipefail
: "${BIN:=cache/gpu-train}" "${DATA:=cache/devdata}" "${WORK:=cache/remote}" "${SEED:=cache/gpu-seed}"
: "${R1_STEPS:=1200}" "${R2_STEPS:=300}"
: "${TRAIN_S:=500}" "${GPU_NAMES:=}" "${TAB12:=}" "${TAB18:=}" "${OUT:=/tmp/gpu-rounds-out}"
: "${TAB12_BASE:=synth-vehicles}" "${SHORT12:=}" "${SHORT_STEPS:=320}" "${TAB12_CUDA:=}"
: "${TAB18_BASE:=synth-vehicles-p18}" "${TAB18_CUDA:=}" "${PACK_STATE:=1}"
S=bench/scripts/train-recipes.sh
t0=$(date +%s)
mkdir -p "$WORK" "$OUT"
if [ ! -f "$WORK/.unpacked" ]; then
  for f in "$SEED"/state-*.tar.xz; do [ -f "$f" ] && tar -C "$WORK" -xJf "$f"; done
  touch "$WORK/.unpacked"
fi
# The binaries, unpacked once into WORK (each train-recipes.sh below would unpack its
# BIN's tarballs again, over binaries that other trainers are running).
mkdir -p "$WORK/bin"
for f in "$BIN"/*.tar.xz; do [ -f "$f" ] && tar -C "$WORK/bin" -xJf "$f"; done
[ -n "$(ls "$BIN"/*.tar.xz 2>/dev/null)" ] || cp "$BIN"/kigan "$BIN"/kigan-train "$WORK/bin"/
BIN="$WORK/bin"
export SYNTH="$WORK/synth"
# Generated once, before the trainers start (train-recipes.sh would generate it too,
# but four invocations at once would race).
K="$BIN/kigan"
# The drone recordings unless every recipe of this call is an idealised one.
smooth() { case "$1" in synth-smooth*) return 0 ;; *) return 1 ;; esac; }
tab12_smooth=0; smooth "$TAB12_BASE" && tab12_smooth=1
tab18_smooth=0; smooth "$TAB18_BASE" && tab18_smooth=1
if [ -n "$GPU_NAMES$SHORT12" ] || { [ -n "$TAB12$TAB12_CUDA" ] && [ $tab12_smooth = 0 ]; } ||
  { [ -n "$TAB18$TAB18_CUDA" ] && [ $tab18_smooth = 0 ]; }; then
  [ -d "$SYNTH/drone-s1" ] || { "$K" synth --out "$SYNTH/drone-s1" --seed 1 --minutes 20 --realism drone &&
    "$K" synth --out "$SYNTH/drone-s3" --seed 3 --minutes 5 --realism drone; } > "$OUT/synth.log" 2>&1
else
  mkdir -p "$SYNTH/drone-s1" "$SYNTH/drone-s3"   # the drone recordings are not used
fi
if [ $tab12_smooth = 1 ] || [ $tab18_smooth = 1 ]; then
  [ -d "$SYNTH/s1" ] || { "$K" synth --out "$SYNTH/s1" --seed 1 --minutes 20 &&
    "$K" synth --out "$SYNTH/s3" --seed 3 --minutes 5; } >> "$OUT/synth.log" 2>&1
else
  mkdir -p "$SYNTH/s1" "$SYNTH/s3"   # the idealised recordings are not used
fi
# Minutes left of this call's TRAIN_S, less RESERVE minutes (the first argument).
left_min() { python3 -c "print(max(0.2, ($TRAIN_S - ($(date +%s) - $t0)) / 60 - ${1:-0}))"; }

COMMON=(BIN="$BIN" DATA="$DATA" PACK=0 RESUME=1)
if [ -n "$GPU_NAMES" ]; then
  # shellcheck disable=SC2086
  env "${COMMON[@]}" DEVICE=cuda PARALLEL=0 RUNS="$WORK/gpu" OUT="$WORK/gpu-out" \
    MINUTES="$(left_min "${GPU_FINISH_MIN:-0}")" FINISH_MIN="${GPU_FINISH_MIN:-0}" \
    bash $S $GPU_NAMES > "$WORK/gpu.out" 2>&1 &
fi
step_of() { # RUNS NAME: the step of the run's latest checkpoint, 0 if none
  [ -f "$1/$2/latest" ] || { echo 0; return; }
  python3 -c "import json; print(json.load(open('$1/$2/$(cat "$1/$2/latest")/meta.json'))['step'])" 2>/dev/null || echo 0
}
# One round of Tables runs of recipe BASE into RUNS, one CPU thread each (TAB_DEVICE=cuda:
# on the card): every NAME whose latest checkpoint is below STEPS trains on (ARGS,
# --max-steps STEPS) until it reaches them or this call's deadline. INIT_FROM in the
# environment passes through.
cpu_round() { # BASE RUNS OUT STEPS ARGS NAMES...
  local base=$1 runs=$2 out=$3 steps=$4 args=$5 todo=() n
  shift 5
  for n in "$@"; do [ "$(step_of "$runs" "$n")" -ge "$steps" ] || todo+=("$n"); done
  [ "${#todo[@]}" -gt 0 ] || return 0
  env "${COMMON[@]}" DEVICE="${TAB_DEVICE:-cpu}" RAYON_NUM_THREADS=1 BATCH=32 CFG= PARALLEL=0 TAB_BASE="$base" \
    MINUTES="$(left_min)" RUNS="$runs" OUT="$out" ARGS="$args --max-steps $steps" bash $S "${todo[@]}"
}
tab_rounds() { # HORIZON NAMES...
  local h=$1; shift
  local base=$TAB12_BASE; [ "$h" = 18 ] && base=$TAB18_BASE
  local r1="$WORK/runs$h" c="" second=() n
  [ "${TAB_DEVICE:-cpu}" = cuda ] && c=c   # its own out/init folders beside the CPU rounds'
  local init="$WORK/init$h$c"
  cpu_round "$base" "$r1" "$WORK/out$h$c" "$R1_STEPS" \
    "--small --checkpoint-every $((R1_STEPS / 6)) --validate-checkpoints" "$@"
  mkdir -p "$init"
  for n in "$@"; do
    [ "$(step_of "$r1" "$n")" -ge "$R1_STEPS" ] || continue
    ln -sfn "$(cd "$r1/$n" && pwd)/$(cat "$r1/$n/best")" "$init/$n"
    second+=("$n")
  done
  [ "${#second[@]}" -gt 0 ] || return 0
  INIT_FROM="$init" cpu_round "$base" "$WORK/fin$h" "$WORK/fout$h$c" "$R2_STEPS" \
    "--lr-g 1e-4 --lr-d 1e-4 --checkpoint-every $((R2_STEPS / 3)) --validate-checkpoints" "${second[@]}"
}
# shellcheck disable=SC2086
[ -n "$SHORT12" ] && cpu_round "$TAB12_BASE" "$WORK/short12" "$WORK/shortout" "$SHORT_STEPS" --small $SHORT12 \
  > "$WORK/short12.out" 2>&1 &
# shellcheck disable=SC2086
[ -n "$TAB12" ] && tab_rounds 12 $TAB12 > "$WORK/tab12.out" 2>&1 &
# shellcheck disable=SC2086
[ -n "$TAB12_CUDA" ] && TAB_DEVICE=cuda tab_rounds 12 $TAB12_CUDA > "$WORK/tab12c.out" 2>&1 &
# shellcheck disable=SC2086
[ -n "$TAB18" ] && tab_rounds 18 $TAB18 > "$WORK/tab18.out" 2>&1 &
# shellcheck disable=SC2086
[ -n "$TAB18_CUDA" ] && TAB_DEVICE=cuda tab_rounds 18 $TAB18_CUDA > "$WORK/tab18c.out" 2>&1 &
while [ "$(jobs -r | wc -l)" -gt 0 ]; do
  sleep 20
  nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader >> "$WORK/gpu-util.txt" 2>/dev/null
  uptime >> "$WORK/load.txt"
done
wait
echo "trained $(($(date +%s) - t0)) s"

# Pack: the summaries and curves of everything; per group the state a fresh machine
# needs to go on (each run's latest checkpoint with its optimizer, its best, the
# pointers). At most 8 files come back.
cd "$WORK" || exit 1
tar -cJf "$OUT/summaries.tar.xz" ./*.out ./*.txt ./*/*.json ./*/*.log ./*/*/losses.jsonl 2>/dev/null
pack() { # NAME DIRS...
  local name=$1; shift
  local files=()
  for r in "$@"; do
    [ -d "$r" ] || continue
    for d in "$r"/*/; do
      d=${d%/}
      [ -f "$d/latest" ] || continue
      files+=("$d/latest" "$d/$(cat "$d/latest")")
      [ -f "$d/best" ] && files+=("$d/best" "$d/$(cat "$d/best")")
      [ -f "$d/losses.jsonl" ] && files+=("$d/losses.jsonl")
    done
  done
  [ "${#files[@]}" -gt 0 ] && tar -cJf "$OUT/state-$name.tar.xz" "${files[@]}"
}
if [ "$PACK_STATE" = 1 ]; then
  pack gpu gpu
  pack tab12 runs12 fin12
  pack tab18 runs18 fin18
  pack short12 short12
fi
ls -la "$OUT"
for f in gpu.out tab12.out tab12c.out tab18.out tab18c.out short12.out; do [ -f "$f" ] && { echo "== $f"; grep -v '^$' "$f" | tail -30; }; done
