name: table2-s2
description: "Table II at the recommended preset (issue 24 item 1): FUSION (cpu-safe) and its ablations (no CEWM, no CBL, short context), the plain DT and fusion-paper, each at cpu-safe's model, budget and schedule, 5 training seeds, on data-s2 (the 720 episodes of collection seed 2, issue 23's replication dataset), with Safe-BC and the cautious expert; policy mismatch, 1.5x and 2x traffic; 60 test episodes from 1,600,000. FUSION, Safe-BC and the expert are issue23-s2's jobs, reused"
dataset: {preset: quick, episodes: 720, seed: 2}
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
  start_seed: 1600000
curves: {methods: []}
workers: 2
