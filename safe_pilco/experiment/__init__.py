"""Experiments: configuration, the learning loop, rollouts and run directories."""
