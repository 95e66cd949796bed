# Sourced by select-eth.sh and score-eth.sh: what "ETH/UCY validation" means for a
# leave-one-out scene, in one place. `val_files SCENE` fills the array `files` with
# every val/ file except the held-out scene's (what the trainer validates on);
# `eval_json CKPT ARGS…` prints `kigan eval --json`'s object for one checkpoint.
K=${KIGAN:-target/release/kigan}
E=${KIGAN_DATA:-../shared/data}/eth_ucy
declare -A held=([eth]=biwi_eth [hotel]=biwi_hotel [univ]=students00 [zara1]=crowds_zara01 [zara2]=crowds_zara02)
val_files() {
  files=()
  local f
  for f in "$E"/val/*.txt; do case "$(basename "$f")" in ${held[$1]}*) ;; *) files+=("$f") ;; esac; done
}
eval_json() {
  local c=$1; shift
  "$K" eval --checkpoint "$c" "$@" --json 2>/dev/null |
    python3 -c "import json,sys; d=json.load(sys.stdin); print(json.dumps(d[0] if isinstance(d,list) else d))"
}
# Fields of a JSON object on stdin, formatted: `fields '{ade:.4f} {scene_ade:.4f}'`.
fields() { python3 -c "import json,sys; print('$1'.format(**json.load(sys.stdin)))"; }
