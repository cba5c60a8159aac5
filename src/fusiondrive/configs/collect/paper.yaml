# The paper's scale: >= 2,000 trajectories and >= 400k steps, all six roads, mixed drivers, BEV on.
# Episodes average ~158 steps with this mix (measured on 36 quick-preset episodes), so 3,000
# episodes give ~470k steps; `fusiondrive dataset info` shows the real count.
description: "3,000 episodes over all six roads, mixed drivers, state + lidar + BEV"
episodes: 3000
episodes_per_unit: 8
seed: 0
bev: true
workers: 2
env:
  roads: [straight, curve, ramp, intersection, t-junction, roundabout]
  traffic_density: 0.15
  traffic_style: normal
  horizon: 1000
level_mixture: {cautious: 0.2, normal: 0.35, aggressive: 0.3, reckless: 0.15}
