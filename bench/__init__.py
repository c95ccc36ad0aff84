"""Benchmarks and reports that measure csm side by side with its baselines."""
