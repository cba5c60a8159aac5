# CDT presets (docs/baselines.md). Same encoder/transformer sizes as configs/train/fusion.yaml
# so the comparison with FUSION is between equal models.
quick:
  # A few CPU minutes: state + lidar, small transformer, FUSION's quick optimizer settings. At
  # lr 3e-4 / batch 32 CDT was starved: it sped at every budget (docs/baselines.md, "cdt").
  steps: 2000
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 200
  modalities: [state, lidar]
  context_length: 10
  embed_dim: 64
  n_layers: 2
  n_heads: 2
  dropout: 0.1
  feature_dim: 32
  latent_dim: 32
  encoder_hidden: 64
cpu:
  # FUSION's `cpu` recipe applied to CDT (the quick model, 2x the updates, cosine lr decay), so
  # that the two sequence models meet at equal training budgets (docs/baselines.md, "cdt").
  steps: 4000
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 300
  lr_decay: cosine
  modalities: [state, lidar]
  context_length: 10
  embed_dim: 64
  n_layers: 2
  n_heads: 2
  dropout: 0.1
  feature_dim: 32
  latent_dim: 32
  encoder_hidden: 64
paper:
  steps: 100000
  batch_size: 64
  lr: 1.0e-4
  warmup_steps: 10000
  modalities: [state, lidar, bev]
  context_length: 10
  embed_dim: 128
  n_layers: 3
  n_heads: 1
  dropout: 0.1
  feature_dim: 64
  latent_dim: 64
  encoder_hidden: 128
