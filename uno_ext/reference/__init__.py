"""Readable, vectorized pure-PyTorch references of every uno op (what tests and benchmarks compare
against)."""
from .voxelize import voxelize_scatter  # noqa: F401
