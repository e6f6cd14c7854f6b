"""Kernels of brakebench.device: per-cycle formulas written once, in numba-compatible
Python (brakebench.jit)."""
