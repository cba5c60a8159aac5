"""fusiondrive.envs"""
