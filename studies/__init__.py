"""Experiments: scenarios, reproductions, benchmarks, sweeps and the command line."""
