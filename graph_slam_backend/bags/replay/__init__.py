"""Offline replay of a bag on the session driver: command line, inputs, outputs, summary."""
