"""fusiondrive: offline safe reinforcement learning for autonomous driving (FUSION and baselines)."""

__version__ = "0.1.0"
