# cpq presets (docs/baselines.md). The per-step Q_c threshold follows from kappa, the
# dataset's horizon and gamma (nets.per_step_cost_threshold).
quick:
  # A few CPU minutes on the quick dataset: state + lidar, small critics.
  steps: 3000
  batch_size: 256
  modalities: [state, lidar]
  hidden: [128, 128]
  actor_lr: 3.0e-4
  critic_lr: 1.0e-3
  vae_lr: 1.0e-3
paper:
  steps: 100000
  batch_size: 256
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  bev_features: 128
