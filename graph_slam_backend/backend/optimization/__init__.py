"""The optimization cycle, its covariance scale and its link to the incremental smoother."""
