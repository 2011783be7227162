"""Benchmarks that drive a running console from outside, as users and scripts do."""
