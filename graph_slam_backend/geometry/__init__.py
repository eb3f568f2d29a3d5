"""Lie groups SE(2) and SE(3), batch-first (numpy only).

:func:`group` returns the module for a dimension, so that code above this tier needs no
``if dim == 2 else`` branches.
"""
