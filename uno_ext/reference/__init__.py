"""Readable, vectorized pure-PyTorch references of every uno op (what tests and benchmarks compare
against)."""
from .raycast import grid_raycast_first_hit, grid_raycast_visibility  # noqa: E402,F401
