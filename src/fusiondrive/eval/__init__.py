"""fusiondrive.eval"""
