"""Benchmarks of ampc (run as ``python -m benchmarks.<name>``; not part of the test suite)."""
