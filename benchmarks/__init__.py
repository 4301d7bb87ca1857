"""Benchmarks: each script prints Markdown tables for docs/benchmarks.md."""
