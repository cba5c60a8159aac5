# bcq-lag presets (docs/baselines.md). The per-step Q_c threshold follows from kappa, the
# dataset's horizon and gamma (nets.per_step_cost_threshold).
quick:
  # A few CPU minutes on the quick dataset: state + lidar, small critics. tau = 0.05: with
  # 0.005 the critics were at ~25% of their fixed point after 3,000 updates, lambda at 0.8 and
  # the policy cost 13.8; with 0.05 lambda reaches ~17 and the cost 0.48 (docs/baselines.md).
  steps: 3000
  tau: 0.05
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
