#!/bin/bash
# The lane's leader as an observation, on validation seeds (docs/research/speeding-cause.md,
# section 19): cpu-safe FUSION trained on all of DATA with modalities state + lidar + leader ("L")
# against the same preset without it ("B"), training seeds 0-2, beside expert:cautious; 60
# validation episodes per setting from 2,000,000 in policy mismatch, 1.5x and 2x traffic.
#
#     bash scripts/research/leader_validation.sh DATA OUT
#
# DATA must be collected with `fusiondrive collect --leader` (section 19 used `--preset quick
# --episodes 720 --seed 4`). Two jobs at a time, one torch thread each; about 1 h 10 min on the
# 2-core box. The adoption rule, written before any result: pooled change L - B over the three
# settings > 0, no setting below minus one standard error, no L run over kappa.
set -eu
DATA=$1
OUT=$2
mkdir -p "$OUT"
export SDL_AUDIODRIVER=dummy
VAL="--episodes 60 --start-seed 2000000 --workers 1"
SETTINGS=("pm|--setting policy-mismatch" "dm|--setting dynamics-mismatch"
  "st|--setting dynamics-mismatch --density-factor 2")
jobs_train() {
  for seed in 0 1 2; do
    echo "fusiondrive train fusion --data $DATA --out $OUT/L-s$seed --preset cpu-safe --seed $seed --threads 1 --set modalities=[state,lidar,leader] > $OUT/train-L-s$seed.log 2>&1"
    echo "fusiondrive train fusion --data $DATA --out $OUT/B-s$seed --preset cpu-safe --seed $seed --threads 1 > $OUT/train-B-s$seed.log 2>&1"
  done
}
jobs_evaluate() {
  for seed in 0 1 2; do
    for variant in L B; do
      for setting in "${SETTINGS[@]}"; do
        echo "fusiondrive evaluate $OUT/$variant-s$seed ${setting#*|} $VAL --out $OUT/val-$variant-s$seed-${setting%%|*}.json > /dev/null 2>&1"
      done
    done
  done
  for setting in "${SETTINGS[@]}"; do
    echo "fusiondrive evaluate expert:cautious --data $DATA ${setting#*|} $VAL --out $OUT/val-expert-${setting%%|*}.json > /dev/null 2>&1"
  done
}
jobs_train | xargs -P 2 -I{} bash -c {}
jobs_evaluate | xargs -P 2 -I{} bash -c {}
