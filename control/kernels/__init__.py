"""Kernels of brakebench.control: the per-cycle formulas written once, in numba-compatible
Python (:mod:`brakebench.jit`)."""
