"""Benchmarks for hlgauss-torch (run as scripts or with ``python -m benchmarks.<name>``)."""
