"""fusiondrive.algos: FUSION, its ablations and the baselines behind one interface."""
