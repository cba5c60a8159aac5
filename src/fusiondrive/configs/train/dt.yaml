# Plain decision transformer presets: the same sizes as FUSION (configs/train/fusion.yaml),
# so the throughput benchmark and the baseline compare equal models.
quick:
  # A few CPU minutes: state + lidar, small transformer.
  steps: 2000
  batch_size: 32
  lr: 3.0e-4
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
