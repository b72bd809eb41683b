#!/usr/bin/env bash
# Results-identity check for speed work: runs a set of configurations and writes each run's JSON
# (wall-time and peak-RSS fields removed) into DIR; compare two DIRs with `diff -r`.
# usage: grid_sim/scripts/identity.sh <grid_sim binary> <out dir>
set -euo pipefail
B=$1
OUT=$2
mkdir -p "$OUT"
strip() { python3 -c '
import json, sys
def s(o):
    if isinstance(o, dict):
        return {k: s(v) for k, v in o.items() if "wall" not in k and k != "peak_rss_mib"}
    if isinstance(o, list):
        return [s(v) for v in o]
    return o
print(json.dumps(s(json.load(sys.stdin)), indent=1, sort_keys=True))'; }
run() {
  local name=$1
  shift
  "$B" run "$@" --format json | strip >"$OUT/$name.json"
}
for c in fixed max-pressure priority-pass pressure-pass; do
  for r in paper reference; do
    run "3x3-$c-$r" --grid 3x3 --controller "$c" --rules "$r" --flow 250 --seeds 3
    run "3x3-$c-$r-400" --grid 3x3 --controller "$c" --rules "$r" --flow 400 --seed 7
  done
done
run 3x3-levels --grid 3x3 --controller priority-pass --level-shares 0.15,0.04,0.01 --level-weights 1,2,4 --preempt-level 3 --seeds 2
run 3x3-pp-levels --grid 3x3 --controller pressure-pass --level-shares 0.15,0.04,0.01 --level-weights 1,2,4 --preempt-level 3 --seeds 2
run 3x3-notimeout --grid 3x3 --controller priority-pass --wrong-lane-timeout off --flow 350 --seed 5
run 12x12-pp-paper --grid 12x12 --controller priority-pass --flow 600 --warmup 0 --duration 1200 --t-min 5 --t-auc 5 --seed 1
run 12x12-press-ref --grid 12x12 --controller pressure-pass --rules reference --flow 400 --warmup 300 --duration 900 --seed 2
run 10x11-mp-ref --grid 10x11 --controller max-pressure --rules reference --flow 500 --warmup 300 --duration 900 --seed 3
run 10x11-fixed --grid 10x11 --controller fixed --flow 300 --warmup 300 --duration 900 --seed 4
run 24x24-pp-600 --grid 24x24 --controller priority-pass --flow 600 --warmup 0 --duration 1500 --t-min 5 --t-auc 5 --seed 1
run 6x6-day --grid 6x6 --day --hours 2 --controller priority-pass --seed 1 --threads 1 --feedback 0
run 6x6-day-2t --grid 6x6 --day --hours 2 --controller pressure-pass --seed 2 --threads 2 --feedback 0
run 8x8-day-feedback --grid 8x8 --day --hours 10 --controller priority-pass --seed 1 --threads 2
echo "$(ls "$OUT" | wc -l) runs in $OUT"
