#!/usr/bin/env bash
# How the vehicle models fare where the roads run another way than the generated
# intersection's: each checkpoint, and CA, scored on a recording turned by each angle
# (`kigan eval --rotate`; CV and CA are unchanged by a turn), as one markdown table of
# minADE / minFDE per agent and per scene, with the mean over the angles.
#
#   bash bench/scripts/eval-turns.sh DATA "0 15 30 45" CHECKPOINT...
#
# EXTRA adds flags to every `kigan eval` (e.g. "--pred 18" or "--stride 5").
set -euo pipefail
D=$1; A=$2; shift 2
K=${KIGAN:-target/release/kigan}
echo "| model | $(for a in $A; do printf '%s° | ' "$a"; done)mean |"
echo "| --- | $(for a in $A; do printf -- '--- | '; done)--- |"
row() { # NAME FLAGS...
  local name=$1; shift
  local cells="" a
  local all=()
  for a in $A; do
    # shellcheck disable=SC2086
    j=$("$K" eval "$@" --data "$D" --rotate "$a" --json ${EXTRA:-} 2>/dev/null)
    all+=("$j")
  done
  python3 - "$name" "${all[@]}" <<'PY'
import json, sys
name, rows = sys.argv[1], [json.loads(x) for x in sys.argv[2:]]
rows = [r[-1] if isinstance(r, list) else r for r in rows]
cell = lambda r: f"{r['ade']:.3f} / {r['fde']:.3f} ({r['scene_ade']:.3f} / {r['scene_fde']:.3f})"
m = {k: sum(r[k] for r in rows) / len(rows) for k in ("ade", "fde", "scene_ade", "scene_fde")}
print(f"| {name} | " + " | ".join(cell(r) for r in rows) + f" | **{cell(m)}** |")
PY
}
row CA --baseline ca
for c in "$@"; do row "\`$c\`" --checkpoint "$c"; done
