"""Kernels of brakebench.emulator: per-cycle formulas written once, in numba-compatible Python (brakebench.jit)."""
