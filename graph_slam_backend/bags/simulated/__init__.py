"""Bags made from simulated pose graphs (``make_bag``): the bag's form and its messages."""
