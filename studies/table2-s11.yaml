name: table2-s11
description: "Table II at the recommended preset with the pace input (issue 24 item 1): FUSION (cpu-safe, told a 22 km/h pace) and its ablations (no CEWM, so no guards; no CBL; short context), the plain DT and fusion-paper, each at cpu-safe's model, budget and schedule, 5 training seeds, on the 720 episodes of collection seed 11 (data-s11, issue 23's fresh dataset, collected again by the study), with Safe-BC and the cautious expert; policy mismatch, 1.5x and 2x traffic; 60 test episodes from 1,900,000 (a test range no page used before)"
dataset: {preset: quick, episodes: 720, seed: 11}
methods: [fusion, fusion-no-cewm, fusion-no-cbl, fusion-short, dt, fusion-paper, bc-safe, expert:cautious]
seeds: [0, 1, 2, 3, 4]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
    fusion-no-cewm: {preset: cpu-safe}
    fusion-no-cbl: {preset: cpu-safe}
    fusion-short: {preset: cpu-safe}
    dt: {preset: cpu-safe}
    fusion-paper: {preset: cpu-safe}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch, stress]
  episodes: 60
  start_seed: 1900000
curves: {methods: []}
workers: 2
