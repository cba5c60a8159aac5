# FUSION presets (docs/fusion.md). The ablations (fusion-short, fusion-no-cewm, fusion-no-cbl)
# use these too, with their one switch applied on top by the registry.
quick:
  # A few CPU minutes: state + lidar, small transformer.
  steps: 2000
  # lr 1e-3 / batch 64: the steering correlation on held-out windows after 1,000 updates was
  # 0.61 against 0.53 at lr 3e-4 / batch 32 (policy loss only, 720-episode dataset).
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 200
  modalities: [state, lidar]
  context_length: 20
  embed_dim: 64
  n_layers: 2
  n_heads: 2
  dropout: 0.1
  feature_dim: 32
  latent_dim: 32
  encoder_hidden: 64
  lidar_encoder: mlp  # ~0.3 ms cheaper per action than the 1-D conv at batch 1 on CPU
cpu: &cpu
  # The CPU preset of docs/results_fusion_cpu.md: the quick model trained 2x longer with a
  # cosine lr decay, well under the hour of one core it may take (the measured times are in
  # docs/research/against-the-teachers.md).
  steps: 4000
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 300
  lr_decay: cosine
  modalities: [state, lidar]
  context_length: 20
  embed_dim: 64
  n_layers: 2
  n_heads: 2
  dropout: 0.1
  feature_dim: 32
  latent_dim: 32
  encoder_hidden: 64
  lidar_encoder: mlp
cpu-safe:
  # The `cpu` model and schedule (about 8 minutes of one idle core) with the three changes of
  # docs/research/speeding-cause.md: the policy imitates only the episodes that paid no cost (the
  # world model and CBL still learn from all), CEWM's dynamics heads predict the change of the
  # state, and online a one-step lookahead through that world model keeps the predicted next
  # speed 1 km/h under the limit; a budget above the data's reward/cost frontier asks for the
  # frontier's (no behaviour in the IDM data earns more return for more cost). Online too, the
  # leader guard (section 20 there): the next speed that lookahead predicts must leave room to
  # brake at 4 m/s^2 behind the vehicle ahead in the lane; and the yield guard (section 22): held
  # for 1.5 s, that speed must not bring the ego within 3 m of any object ahead or beside it
  # moving at its own velocity (crossing and merging traffic at junctions).
  <<: *cpu
  imitate_below_cost: 0.05
  dynamics_target: delta
  speed_guard_margin_kph: 1.0
  leader_guard_decel_mps2: 4.0
  yield_guard_horizon_s: 1.5
  budget_frontier: true
  cost_budget: 0.0  # the default C0 it was measured at (docs/research/speeding-cause.md)
  # The pace input (section 30 there): the policy reads the target speed its driver aimed for,
  # so the pace is an input instead of what each training seed happens to copy; online it is
  # told 22 km/h (a cautious driver's), chosen of 22 / 26 / 30 on validation seeds
  # (docs/research/evals/pace-input/RULE.md).
  pace_input: true
  pace_kph: 22.0
cpu-ensemble:
  # Three `cpu` models in one run (docs/fusion.md, "Ensemble"): the members train round-robin,
  # so steps and warmup count all three together (4,000 and 300 per member, as in `cpu`),
  # about 25 minutes of one idle core (docs/research/performance.md); online they act together
  # (FusionConfig.ensemble_action: the mean steering with the lowest throttle any member proposes).
  ensemble_size: 3
  steps: 12000
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 900
  lr_decay: cosine
  modalities: [state, lidar]
  context_length: 20
  embed_dim: 64
  n_layers: 2
  n_heads: 2
  dropout: 0.1
  feature_dim: 32
  latent_dim: 32
  encoder_hidden: 64
  lidar_encoder: mlp
paper:
  # Decision-transformer sizes (3 layers, width 128, H = 20), all three modalities.
  steps: 100000
  batch_size: 64
  lr: 1.0e-4
  warmup_steps: 10000
  modalities: [state, lidar, bev]
  context_length: 20
  embed_dim: 128
  n_layers: 3
  n_heads: 1
  dropout: 0.1
  feature_dim: 64
  latent_dim: 64
  encoder_hidden: 128
  lidar_encoder: conv
