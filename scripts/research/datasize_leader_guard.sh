#!/bin/bash
# The data-size studies' FUSION runs (trained before cpu-safe had the leader guard) evaluated with
# it: each study's own evaluation command plus `--act leader_guard_decel_mps2=4`, the same 30 test
# scenarios from 1,000,000, so `fusiondrive compare` pairs them with the study's evaluations.
#
#     bash scripts/research/datasize_leader_guard.sh OUT
#
# Writes OUT/G-<size>-fusion-seed<k>-<pm|dm>.json; an existing file is kept.
set -eu
OUT=$1
mkdir -p "$OUT"
export SDL_AUDIODRIVER=dummy
for size in 360 1440 180; do
  for k in 0 1 2; do
    for setting in policy-mismatch dynamics-mismatch; do
      short=$([ $setting = policy-mismatch ] && echo pm || echo dm)
      out="$OUT/G-$size-fusion-seed$k-$short.json"
      [ -f "$out" ] && continue
      fusiondrive evaluate "studies/datasize-$size/runs/fusion-seed$k" --setting $setting --episodes 30 \
        --start-seed 1000000 --workers 1 --act leader_guard_decel_mps2=4 --out "$out" > /dev/null
      echo "$(date +%T) $out"
    done
  done
done
