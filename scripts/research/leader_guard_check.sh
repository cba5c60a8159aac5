#!/bin/bash
# The leader guard (FusionConfig.leader_guard_decel_mps2; docs/research/speeding-cause.md,
# section 20) on finished cpu-safe runs trained before the preset had it: each run evaluated with
# `--act leader_guard_decel_mps2=4`, beside the same run's evaluation without it, on the same seeds.
#
#     bash scripts/research/leader_guard_check.sh OUT START_SEED "RUN_0 RUN_1 ..." [SETTINGS]
#
# SETTINGS: any of pm (policy mismatch), dm (1.5x traffic), st (2x traffic); default all three.
# Writes OUT/G-<run name>-<setting>.json, 60 episodes each, one worker; an existing file is kept.
# Section 20 ran it on data-s4's validation seeds (START_SEED 2000000, the decision) and on the
# test seeds of studies/issue23-s2 (1600000) and studies/table1-ensembles-s7 (1000000).
set -eu
OUT=$1
START=$2
RUNS=$3
SETTINGS=${4:-"pm dm st"}
mkdir -p "$OUT"
export SDL_AUDIODRIVER=dummy
# shellcheck source=scripts/research/_settings.sh
. "$(dirname "$0")/_settings.sh"
for run in $RUNS; do
  for setting in $SETTINGS; do
    flags=$(setting_flags "$setting") || exit 2
    out="$OUT/G-$(basename "$run")-$setting.json"
    [ -f "$out" ] && continue
    # shellcheck disable=SC2086
    fusiondrive evaluate "$run" $flags --episodes 60 --start-seed "$START" --workers 1 \
      --act leader_guard_decel_mps2=4 --out "$out" > /dev/null
    echo "$(date +%T) $out"
  done
done
