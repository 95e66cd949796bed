#!/usr/bin/env bash
# Sets the noise scale a shipped model samples with (`noise_scale` in its config.json,
# `KiGanConfig::noise_scale`), as chosen by bench/scripts/noise-scale.sh on validation.
#
#   bash bench/scripts/set-noise-scale.sh models/eth-ucy-zara2 1.5
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: set-noise-scale.sh MODEL_DIR SCALE" >&2; exit 2; }
python3 - "$1/config.json" "$2" <<'PY'
import json, sys
path, scale = sys.argv[1], float(sys.argv[2])
c = json.load(open(path))
c["noise_scale"] = scale
with open(path, "w") as f:
    json.dump(c, f, indent=2)
    f.write("\n")
print(f"{path}: noise_scale = {scale}")
PY
