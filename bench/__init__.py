"""Benchmark scripts (`make bench`); results go to bench/results/ as JSON."""
