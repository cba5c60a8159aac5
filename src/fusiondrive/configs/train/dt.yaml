# Plain decision transformer presets: FUSION's sizes (configs/train/fusion.yaml), so the throughput
# benchmark and the baseline compare equal models. Only what differs from fusion.yaml is here; the
# method itself (no cost token, no world model, MSE actions) is DTConfig's defaults, which no
# fusion.yaml section may set.
inherit: fusion
quick:
  batch_size: 32
  lr: 3.0e-4
