"""Benchmark, training-provenance and experiment scripts (run from the repository root with
`python -m benchmarks.<folder>.<script>`; see benchmarks/README.md)."""
