#!/bin/bash
# Issue 23's claim against the cautious expert over 180 test scenarios: the 120 scenarios after the
# 60 that leader_guard_check.sh evaluated, for expert:cautious and for each guarded cpu-safe run
# (`--act leader_guard_decel_mps2=4`: a no-op for runs trained with the guard in the preset).
#
#     bash scripts/research/leader_guard_more_scenarios.sh OUT START_SEED DATA "RUN_0 RUN_1 ..."
#
# START_SEED: the first of the 120 scenarios (the earlier 60 start 60 below it); DATA: the dataset
# the runs were trained on (the expert's env config comes from it). Writes
# OUT/<expert|G-<run name>>-<pm|dm|st>.json, 120 episodes each, one worker; an existing file is
# kept, so a stopped run resumes. Section 21 of docs/research/speeding-cause.md ran these same
# evaluate commands (as a two-worker queue) for data-s7 (1000060) and data-s2 (1600060).
set -eu
OUT=$1
START=$2
DATA=$3
RUNS=$4
mkdir -p "$OUT"
export SDL_AUDIODRIVER=dummy
# shellcheck source=scripts/research/_settings.sh
. "$(dirname "$0")/_settings.sh"
evaluate() {
  local out=$1
  shift
  [ -f "$out" ] && return 0
  fusiondrive evaluate "$@" --episodes 120 --start-seed "$START" --workers 1 --out "$out" > /dev/null
  echo "$(date +%T) $out"
}
# Settings in the outer loop: a stopped run leaves whole settings (every run and the expert) done.
for setting in st dm pm; do
  # shellcheck disable=SC2046
  evaluate "$OUT/expert-$setting.json" expert:cautious --data "$DATA" $(setting_flags $setting)
  for run in $RUNS; do
    # shellcheck disable=SC2046
    evaluate "$OUT/G-$(basename "$run")-$setting.json" "$run" $(setting_flags $setting) --act leader_guard_decel_mps2=4
  done
done
