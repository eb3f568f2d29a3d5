"""Evaluation: trajectory metrics (ATE / RPE), simulated pose graphs, plots."""
