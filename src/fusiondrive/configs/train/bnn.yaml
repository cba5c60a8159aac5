# BNN presets (docs/baselines.md): one ensemble member per sensor subset.
quick:
  steps: 3000
  batch_size: 256
  lr: 1.0e-3
  modalities: [state, lidar]
  hidden: [128, 128]
  members: [state, lidar, state+lidar]
paper:
  steps: 100000
  batch_size: 256
  lr: 3.0e-4
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  bev_features: 128
  members: [state, lidar, bev, state+lidar+bev]
