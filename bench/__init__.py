"""Benchmark scripts (`make bench`). Each writes JSON to bench/results/ and prints a table."""
