name: table3-road-ablation
description: "Table III's ablation rows in road shift (issue 26 item 2): FUSION (cpu-safe) without CEWM and without CBL beside FUSION itself, trained on Table III's road-shift collection (collection seed 3, four roads) and tested on the two held-out roads, 3 training seeds, 60 test episodes from 1,800,000, the same calibration rule as Table III"
dataset: {preset: quick, episodes: 720, seed: 3}
methods: [fusion, fusion-no-cewm, fusion-no-cbl]
seeds: [0, 1, 2]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
    fusion-no-cewm: {preset: cpu-safe}
    fusion-no-cbl: {preset: cpu-safe}
evaluate:
  settings: [road-shift]
  episodes: 60
  start_seed: 1800000
curves: {methods: []}
calibrate: {methods: all, budgets: [0, 0.5, 1], episodes: 20, start_seed: 2100000}
workers: 2
