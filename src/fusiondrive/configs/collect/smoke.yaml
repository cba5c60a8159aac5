# Seconds: a tiny dataset for tests and CI. Short horizon, so most episodes time out.
description: "6 short episodes (horizon 30) over all six roads, BEV on; for tests"
episodes: 6
episodes_per_unit: 2
seed: 0
bev: true
workers: 1
env:
  roads: [straight, curve, ramp, intersection, t-junction, roundabout]
  traffic_density: 0.15
  traffic_style: normal
  horizon: 30
level_mixture: {cautious: 0.2, normal: 0.35, aggressive: 0.3, reckless: 0.15}
