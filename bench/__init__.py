"""Benchmarks: they print ratios and write JSON; they are not tests."""
