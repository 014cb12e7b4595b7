"""Judging a bundle: on the edge (RMSE, latency, instruction counts), in the PIL closed loop, the gates and the registry, the report."""
