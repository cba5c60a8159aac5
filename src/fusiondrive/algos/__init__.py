"""fusiondrive.algos"""
