"""Benchmarks (not tests): print tables and write JSON. Run from the repository root, e.g.
`python -m bench.sampler` and `python -m bench.http`."""
