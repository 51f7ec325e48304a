"""Benchmark scripts (not part of the product); results go to bench/results/."""
