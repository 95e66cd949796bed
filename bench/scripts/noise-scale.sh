#!/usr/bin/env bash
# Scores one shipped model at several noise scales (`kigan eval --noise-scale`, the
# standard deviation its K samples are drawn with; 1 = as trained) on the model's
# validation data, minADE per agent and per scene and their sum (the shipping rule),
# then on its test data. Choose the scale on the first; the second is the test.
#
#   bash bench/scripts/noise-scale.sh MODEL "1.0 1.15 1.3 1.5"
#
# MODELS: the folder of the models (default models/, a copy with candidates to compare).
# MODEL: eth-ucy-{eth,hotel,univ,zara1,zara2} (validation: every val/ file but the
# held-out scene's; test: the held-out scene's), synth-vehicles / synth-vehicles-p18
# (validation: drone seed 3 at turns of 0, 15, 30, 45 degrees, every second window, the
# mean; test: drone seed 2 at 0 and 45 degrees), sind-pedestrians / sind-ped-from-cq /
# sind-ped-from-cc (validation: the trainer's split, the last 20 % of each recording,
# scored by a zero-rate step of kigan-train on a copy of the model with the scale set;
# test: the other city, every window). Generated recordings in SYNTH
# (cache/data-synth: kigan synth --seed 2|3 --minutes 5 --realism drone).
# CV_SAMPLE=true|false: score with the last of the K samples constant velocity or not
# (`kigan eval --cv-sample`, `cv_sample` in config.json); unset: as configured.
set -euo pipefail
m=$1; scales=$2
D=${KIGAN_DATA:-../shared/data}; S=${SYNTH:-cache/data-synth}; B=${BIN:-target/release}
M=${MODELS:-models}
. "$(dirname "$0")/eth-val.sh"
# Mean of kigan eval --json's per-agent and per-scene minADE over the lines on stdin.
mean() { python3 -c "
import json,sys
r=[json.loads(l) for l in sys.stdin if l.strip()]
a=sum(d['ade'] for d in r)/len(r); s=sum(d['scene_ade'] for d in r)/len(r)
print(f'{a:.4f} / {s:.4f} ({a+s:.4f})')"; }
T=$(mktemp -d); trap 'rm -rf "$T"' EXIT
cvs=(); [ -n "${CV_SAMPLE:-}" ] && cvs=(--cv-sample "$CV_SAMPLE")
for x in $scales; do
  case "$m" in
    eth-ucy-*)
      s=${m#eth-ucy-}; val_files "$s"
      v=$(eval_json "$M/$m" --data "${files[@]}" --noise-scale "$x" "${cvs[@]}" | mean)
      t=$(eval_json "$M/$m" --eth-scene "$s" --eth-root "$E" --noise-scale "$x" "${cvs[@]}" |
        fields '{ade:.3f} / {fde:.3f} | {scene_ade:.3f} / {scene_fde:.3f}') ;;
    synth-vehicles*)
      p=(); [ "$m" = synth-vehicles-p18 ] && p=(--pred 18)
      v=$(for r in 0 15 30 45; do
        eval_json "$M/$m" --data "$S/drone-s3" "${p[@]}" --stride 2 --rotate "$r" --noise-scale "$x" "${cvs[@]}"
      done | mean)
      t=$(for r in 0 45; do
        eval_json "$M/$m" --data "$S/drone-s2" "${p[@]}" --rotate "$r" --noise-scale "$x" "${cvs[@]}" |
          fields '{ade:.3f} / {fde:.3f} | {scene_ade:.3f} / {scene_fde:.3f}'
      done | paste -sd' ' | sed 's/ \([0-9.]* \/ [0-9.]* |\)/ · \1/') ;;
    sind-*)
      cq=$D/sind/chongqing_6_22_NR_1; cc=$D/sind/changchun_pudong_507_009
      case "$m" in
        sind-pedestrians) data=("$cq" "$cc"); other=() ;;
        sind-ped-from-cq) data=("$cq"); other=("$cc") ;;
        *) data=("$cc"); other=("$cq") ;;
      esac
      rm -rf "$T/m" "$T/o"; cp -r "$M/$m" "$T/m"
      bash "$(dirname "$0")/set-noise-scale.sh" "$T/m" "$x" > /dev/null
      [ -z "${CV_SAMPLE:-}" ] || python3 -c "
import json,sys; p=sys.argv[1]; c=json.load(open(p)); c['cv_sample']=sys.argv[2]=='true'
json.dump(c,open(p,'w'),indent=2)" "$T/m/config.json" "$CV_SAMPLE"
      "$B/kigan-train" --data "${data[@]}" --val-fraction 0.2 --val-windows 0 --init-from "$T/m" \
        --lr-g 0 --lr-d 0 --max-steps 1 --device cpu --k 20 --batch 32 --no-progress --json \
        --out "$T/o" > "$T/o.json" 2> /dev/null
      v=$(python3 -c "
import json,sys; v=json.load(open(sys.argv[1]))['val']
a=v['ade']; c=v['scene_ade']
print(f'{a:.4f} / {c:.4f} ({a+c:.4f})')" "$T/o.json")
      if [ "${#other[@]}" -gt 0 ]; then
        t=$(eval_json "$M/$m" --data "${other[@]}" --noise-scale "$x" "${cvs[@]}" |
          fields '{ade:.3f} / {fde:.3f} | {scene_ade:.3f} / {scene_fde:.3f}')
      else t="–"; fi ;;
    *) echo "noise-scale.sh: unknown model $m" >&2; exit 2 ;;
  esac
  echo "$m scale $x | validation $v | test $t"
done
