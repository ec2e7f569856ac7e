"""Readable, vectorized pure-PyTorch references of every uno op (what tests and benchmarks compare
against)."""

from .render import render_depth  # noqa: F401
