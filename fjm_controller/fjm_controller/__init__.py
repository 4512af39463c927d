"""Adaptive finite-time synergetic controller, estimator, trajectories, metrics, nodes and tools."""
