"""Benchmark scripts; each writes JSON to bench/results/ (numbers are reported, never asserted)."""
