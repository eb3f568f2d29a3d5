"""The parameter table and its readers.

Its fields and their types, the ROS rows, the live and read-only sets, the parameters file.
"""
