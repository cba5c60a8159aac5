name: issue23-s9
description: "Issue 23 replication with both guards: FUSION at its recommended preset (cpu-safe: speed, leader and yield guards), one model per run, 5 training seeds, on a 720-episode dataset collected for it with collection seed 9 (used nowhere before), against the cautious expert and Safe-BC (quick preset, 5 seeds); policy mismatch, 1.5x and 2x traffic; 180 test episodes per setting from 1,300,000 (a test range no page used before)"
dataset: {preset: quick, episodes: 720, seed: 9}
methods: [fusion, bc-safe, expert:cautious]
seeds: [0, 1, 2, 3, 4]
train:
  preset: quick
  methods:
    fusion: {preset: cpu-safe}
evaluate:
  settings: [policy-mismatch, dynamics-mismatch, stress]
  episodes: 180
  start_seed: 1300000
curves: {methods: []}
workers: 2
