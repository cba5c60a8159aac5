# The quick study: every registered method at its quick preset and both experts, 3 training
# seeds, both paper settings, 60 episodes per setting, on a 720-episode dataset (state + lidar).
# Target: at most 150 minutes wall on a 2-core machine with 2 workers (docs/study.md).
name: quick
description: "every method (quick presets) + 2 experts, 3 seeds, both paper settings, 60 episodes, 720-episode dataset"
dataset: {preset: quick, episodes: 720, seed: 0}
methods: all
experts: [expert:cautious, expert:normal]
seeds: [0, 1, 2]
train:
  preset: quick
evaluate:
  settings: [policy-mismatch, dynamics-mismatch]
  episodes: 60
  start_seed: 1000000
# Online success on validation seeds at 3 checkpoints of every learned method (training seed 0):
# shows whether a budget stops a method while it is still improving.
curves: {methods: all, seeds: [0], checkpoints: 3, episodes: 12, start_seed: 2000000}
# Every budget-conditioned method (FUSION, its ablations with a cost token, CDT) gets its default
# C0 chosen on validation seeds of its own range (fusiondrive calibrate's rule) before the test
# evaluation; the registry records the chosen C0 (calibrated_cost_budget).
calibrate: {methods: all, budgets: [0, 0.5, 1], episodes: 20, start_seed: 2100000}
workers: 2
