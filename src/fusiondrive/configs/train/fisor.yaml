# fisor presets (docs/baselines.md, "fisor"). FISOR is a hard-constraint method: kappa does not
# enter; a step with cost > violation_cost is a violation.
quick:
  # A few CPU minutes on the quick dataset: state + lidar, small networks. The learning rates
  # and tau = 0.05 follow the quick presets of the other critic-based baselines (bcq-lag measured
  # that with tau = 0.005 its critics were far from their fixed point after 3,000 updates); they
  # are not tuned for FISOR.
  steps: 3000
  batch_size: 256
  modalities: [state, lidar]
  hidden: [128, 128]
  actor_hidden: [128, 128]
  lr: 1.0e-3
  critic_lr: 1.0e-3
  tau: 0.05
paper:
  # The authors' critic sizes, learning rates and tau (the class defaults); 100k updates like
  # every baseline's paper preset (the authors train 1M).
  steps: 100000
  batch_size: 256
  modalities: [state, lidar, bev]
  hidden: [256, 256]
  actor_hidden: [256, 256, 256]
  bev_features: 128
