"""Kernels of brakebench.device: per-cycle formulas written once (see brakebench.jit)."""
