"""fusiondrive.algos: FUSION, its ablations and the baselines behind one interface."""

from fusiondrive.algos.runs import RunInfo, load_algorithm, load_policy

__all__ = ["RunInfo", "load_algorithm", "load_policy"]
