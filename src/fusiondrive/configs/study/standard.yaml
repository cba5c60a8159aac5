# The standard study: the quick study with 4x longer training budgets (several hours on 2
# cores; stop and restart it any number of times), plus the stress shift.
name: standard
description: "every method, 3 seeds, 4x the quick training budgets, both paper settings + stress, 60 episodes"
dataset: {preset: quick, episodes: 720, seed: 0}
methods: all
experts: [expert:cautious, expert:normal]
seeds: [0, 1, 2]
train:
  preset: quick
  methods:
    bc-safe: {steps: 12000}
    bcq-lag: {steps: 12000}
    bear-lag: {steps: 12000}
    bnn: {steps: 12000}
    cpq: {steps: 12000}
    gsa: {steps: 12000}
    icil: {steps: 12000}
    fisor: {steps: 12000}
    cdt: {steps: 8000}
    dt: {steps: 8000}
    # FUSION's CPU recipe at its own 4,000 updates: on 720 episodes its held-out action NLL is
    # best at 3-5k updates and worse after (docs/research/performance.md, "Training length").
    fusion: {preset: cpu}
    fusion-short: {steps: 8000}
    fusion-no-cewm: {steps: 8000}
    fusion-no-cbl: {steps: 8000}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch, stress]
  episodes: 60
  start_seed: 1000000
curves: {methods: all, checkpoints: 4, episodes: 12, start_seed: 2000000}
calibrate: {methods: all, budgets: [0, 0.5, 1], episodes: 30, start_seed: 2100000}
workers: 2
