name: table1-ensembles-s7
description: "Table I with ensembles for everyone: FUSION (cpu-safe) and Safe-BC, BCQ-Lag, CDT (quick), each also as one ensemble of its 3 seeds' runs (cautious action), and FISOR (quick, Gaussian actor; single runs); the cautious expert; both paper settings; 60 test episodes; data-s7"
dataset: {path: ../exp/data-s7}
methods: [fusion, bc-safe, bcq-lag, cdt, fisor, expert:cautious]
seeds: [0, 1, 2]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch]
  episodes: 60
  start_seed: 1000000
curves: {methods: []}
calibrate: {methods: [cdt], budgets: [0, 0.5, 1], episodes: 20, start_seed: 2100000}
ensembles: {methods: [fusion, bc-safe, bcq-lag, cdt], action: cautious}
workers: 2
