# Safe BC presets (docs/baselines.md). Trains only on episodes with cost < kappa.
quick:
  # A few CPU minutes on the quick dataset: state + lidar.
  steps: 3000
  batch_size: 256
  lr: 1.0e-3
  modalities: [state, lidar]
  hidden: [128, 128]
paper:
  steps: 100000
  batch_size: 256
  lr: 3.0e-4
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  bev_features: 128
