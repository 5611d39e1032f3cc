"""Benchmarks and studies: they print figures (medians and percentiles); tests check correctness."""
