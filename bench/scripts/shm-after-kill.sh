#!/usr/bin/env bash
# Whether a SIGKILLed metrics stage leaves shared memory behind: a live `kigan run`
# (no model, the 3x-density drone recording of `kigan-bench soak`, looped), metrics
# killed after 15 s and restarted by the launcher; /dev/shm entries counted before the
# kill, 2, 4, 8 and 12 s after it, and after the run stops. Run it alone on the machine
# (it counts every entry of /dev/shm).
#
#   K=target/release/kigan bash bench/scripts/shm-after-kill.sh
set -uo pipefail
K=${K:-target/release/kigan}
rec=${REC:-cache/bench/synth/synth-s2-m5-d3-drone}
"$K" run --data "$rec" --loop --speed 1 --restart on-failure --prefix "shmprobe/$$" --no-model \
  > /tmp/shm-after-kill.log 2>&1 &
root=$!
sleep 15
echo "before the kill: $(ls /dev/shm | wc -l)"
kill -9 "$(pgrep -P "$root" -f " metrics " | head -1)"
prev=0
for t in 2 4 8 12; do sleep $((t - prev)); prev=$t; echo "${t} s after: $(ls /dev/shm | wc -l)"; done
kill -INT "$root"; wait "$root"
echo "after the stop: $(ls /dev/shm | wc -l)"
