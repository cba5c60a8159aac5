# GSA presets (docs/baselines.md): gate over linear experts. quick: 10k updates, where the
# validation success was still rising at 3k (0.48) and reached 0.67 (docs/baselines.md, "Budgets").
quick:
  steps: 10000
  batch_size: 256
  lr: 1.0e-3
  modalities: [state, lidar]
  hidden: [128, 128]
  num_experts: 8
paper:
  steps: 100000
  batch_size: 256
  lr: 3.0e-4
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  bev_features: 128
  num_experts: 16
