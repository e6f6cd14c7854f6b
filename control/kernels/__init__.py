"""Kernels of brakebench.control: per-cycle formulas written once (see brakebench.jit)."""
