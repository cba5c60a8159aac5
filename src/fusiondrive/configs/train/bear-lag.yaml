# bear-lag presets (docs/baselines.md). The per-step Q_c threshold follows from kappa, the
# dataset's horizon and gamma (nets.per_step_cost_threshold).
quick:
  # A few CPU minutes on the quick dataset: state + lidar, small critics. tau = 0.05 as for
  # bcq-lag: with 0.005 lambda was still ~1 at 3,000 updates; with 0.05 it reaches ~15.
  # 10,000 updates (~7 min on one core): validation success 0.67 at 3,000, 0.78 at 10,000
  # (docs/baselines.md, "Budgets").
  steps: 10000
  tau: 0.05
  actor_warmup_steps: 500
  batch_size: 256
  modalities: [state, lidar]
  hidden: [128, 128]
  actor_lr: 3.0e-4
  critic_lr: 1.0e-3
  vae_lr: 1.0e-3
paper:
  steps: 100000
  actor_warmup_steps: 20000  # BEAR's own warm start
  batch_size: 256
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  bev_features: 128
