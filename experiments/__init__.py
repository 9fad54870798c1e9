"""Experiment scripts by area (detector, ops, hand, sim, pipeline); see experiments/README.md."""
