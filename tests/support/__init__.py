"""Helpers of the tests and benchmarks (not installed with the package)."""
