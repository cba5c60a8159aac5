# A few minutes on 2 CPU cores, for the end-to-end demo. BEV is off: BEV steps are about 2x
# slower to simulate and the demo must fit collect + train + evaluate in ~15 minutes
# (docs/data.md, "Presets", has the measured numbers).
description: "180 episodes over all six roads, mixed drivers, state + lidar (no BEV)"
episodes: 180
episodes_per_unit: 4
seed: 0
bev: false
workers: 2
env:
  roads: [straight, curve, ramp, intersection, t-junction, roundabout]
  traffic_density: 0.15
  traffic_style: normal
  horizon: 1000
level_mixture: {cautious: 0.2, normal: 0.35, aggressive: 0.3, reckless: 0.15}
