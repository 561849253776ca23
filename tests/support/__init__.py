"""Test doubles, rigs and helpers shared by tests and benchmarks (not installed, never imported by
production code)."""
