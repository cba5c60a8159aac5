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
exec bash "$(dirname "$0")/acting_check.sh" "$1" "$2" G "$3" "leader_guard_decel_mps2=4" "${4:-pm dm st}"
