name: issue23-s2
description: "Issue 23 replication: FUSION at its recommended preset (cpu-safe), one model per run, 5 training seeds, on a 720-episode dataset collected for it with collection seed 2 (used nowhere before), against the cautious expert and Safe-BC (quick preset); policy mismatch, 1.5x and 2x traffic; 60 test episodes per setting from 1,600,000 (a test range no page used before)"
dataset: {preset: quick, episodes: 720, seed: 2}
methods: [fusion, bc-safe, expert:cautious]
seeds: [0, 1, 2, 3, 4]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch, stress]
  episodes: 60
  start_seed: 1600000
curves: {methods: []}
workers: 2
