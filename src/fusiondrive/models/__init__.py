"""fusiondrive.models"""
