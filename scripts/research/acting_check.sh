#!/bin/bash
# Finished runs evaluated with acting settings (`fusiondrive evaluate --act KEY=VALUE`, e.g. a
# guard), EPISODES (default 60) per setting on the same scenario seeds for every run, one worker each.
#
#     bash scripts/research/acting_check.sh OUT START_SEED TAG "RUN_0 RUN_1 ..." "KEY=VALUE ..." [SETTINGS] [EPISODES]
#
# SETTINGS: any of pm (policy mismatch), dm (1.5x traffic), st (2x traffic); default all three.
# "KEY=VALUE ..." may be "" (the runs as trained). Writes OUT/TAG-<run name>-<setting>.json; an
# existing file is kept, so a re-run resumes. Two copies of the same command may run at once (one
# per core): each takes the next evaluation no copy has claimed (OUT/TAG-...json.claim; a copy
# stopped mid-evaluation leaves its claim behind: delete it to run that evaluation again).
set -eu
OUT=$1
START=$2
TAG=$3
RUNS=$4
ACTS=$5
SETTINGS=${6:-"pm dm st"}
EPISODES=${7:-60}
mkdir -p "$OUT"
export SDL_AUDIODRIVER=dummy
# shellcheck source=scripts/research/_settings.sh
. "$(dirname "$0")/_settings.sh"
act_flags=""
for act in $ACTS; do
  act_flags="$act_flags --act $act"
done
for run in $RUNS; do
  for setting in $SETTINGS; do
    flags=$(setting_flags "$setting") || exit 2
    out="$OUT/$TAG-$(basename "$run")-$setting.json"
    [ -f "$out" ] && continue
    mkdir "$out.claim" 2> /dev/null || continue
    # shellcheck disable=SC2086
    fusiondrive evaluate "$run" $flags --episodes "$EPISODES" --start-seed "$START" --workers 1 \
      $act_flags --out "$out" > /dev/null
    rmdir "$out.claim"
    echo "$(date +%T) $out"
  done
done
