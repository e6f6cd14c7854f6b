"""Kernels of brakebench.emulator: per-cycle formulas written once (see brakebench.jit)."""
