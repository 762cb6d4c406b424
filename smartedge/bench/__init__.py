"""Benchmarks: scorers (PCP on Shelf) and the `smartedge bench …` commands built on them."""
