"""Kernels of brakebench.control: per-cycle formulas written once, in numba-compatible Python (brakebench.jit)."""
