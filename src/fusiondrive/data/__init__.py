"""fusiondrive.data"""
