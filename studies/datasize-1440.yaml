name: datasize-1440
description: "Issue 24 data-size curve, 1440 episodes: the first 1440 episodes of collection seed 7 (nested: data-s7 holds the first 720, episode i is a pure function of the seed and i); FUSION (cpu-safe), Safe-BC, BCQ-Lag, CDT (quick, CDT's C0 calibrated as in table1-ensembles-s7); 3 training seeds; both paper settings; 30 test episodes from 1,000,000"
dataset: {preset: quick, episodes: 1440, seed: 7}
methods: [fusion, bc-safe, bcq-lag, cdt]
seeds: [0, 1, 2]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch]
  episodes: 30
  start_seed: 1000000
curves: {methods: []}
calibrate: {methods: [cdt], budgets: [0, 0.5, 1], episodes: 20, start_seed: 2100000}
workers: 2
