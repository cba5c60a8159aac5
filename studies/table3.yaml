name: table3
description: "Table III (issue 26): every registered method at its recommended preset (FUSION cpu-safe, the baselines quick) and both experts, 3 training seeds, all five settings (policy mismatch, 1.5x traffic, 2x traffic, road shift, style shift), 60 test episodes per setting from 1,800,000 (a test range no page used before), C0 calibrated on validation seeds by the quick study's rule, on a 720-episode dataset collected for it with collection seed 3 (used nowhere before); the shift settings train on their own collections (road shift: four roads; style shift: no cautious drivers)"
dataset: {preset: quick, episodes: 720, seed: 3}
methods: all
exclude: [fusion-paper, fusion-short, fusion-no-cewm, fusion-no-cbl]
experts: [expert:cautious, expert:normal]
seeds: [0, 1, 2]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
evaluate:
  settings: all
  episodes: 60
  start_seed: 1800000
curves: {methods: []}
calibrate: {methods: all, budgets: [0, 0.5, 1], episodes: 20, start_seed: 2100000}
workers: 2
