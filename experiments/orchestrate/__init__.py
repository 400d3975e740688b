"""Orchestration on top of the experiments: the demo, the synthetic data recipe, sweeps."""
