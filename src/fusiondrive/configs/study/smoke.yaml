# CI: every method and both experts, one seed, tiny budgets and nets, 2 episodes per setting
# on the 6-episode smoke dataset (horizon 30). Checks that the registry and the tables fill.
name: smoke
description: "every method, 1 seed, 10 steps with tiny nets, 2 episodes per setting (CI)"
dataset: {preset: smoke}
methods: all
experts: [expert:cautious, expert:normal]
seeds: [0]
train:
  preset: quick
  steps: 10
  # Applied to every method that has the field (a method keeps its own switch, e.g. FUSION Short's H=5).
  overrides: {batch_size: 16, embed_dim: 16, feature_dim: 16, latent_dim: 16, encoder_hidden: 16, n_layers: 1}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch]
  episodes: 2
  start_seed: 1000000
curves: {methods: [fusion], checkpoints: 2, episodes: 2, start_seed: 2000000}
calibrate: {methods: [fusion], budgets: [0, 1], episodes: 1, start_seed: 2100000}
workers: 2
