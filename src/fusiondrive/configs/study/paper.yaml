# The paper study: 5 seeds, paper presets, the 3,000-episode BEV dataset, every setting
# (the paper's two and the held-out shifts). Not run on a laptop: plan it with --dry-run and
# run it on a Ray cluster (--backend ray --address HEAD:6379).
name: paper
description: "every method (paper presets) + 2 experts, 5 seeds, all settings, 3,000-episode BEV dataset"
dataset: {preset: paper, seed: 0}
methods: all
experts: [expert:cautious, expert:normal]
seeds: [0, 1, 2, 3, 4]
train:
  preset: paper
evaluate:
  settings: all
  episodes: 120
  start_seed: 1000000
curves: {methods: all, checkpoints: 5, episodes: 30, start_seed: 2000000}
calibrate: {methods: all, budgets: [0, 0.5, 1], episodes: 60, start_seed: 2100000}
shift:
  train_roads: [straight, curve, ramp, intersection]
  drop_level: cautious
  stress_density_factor: 2.0
workers: 16
