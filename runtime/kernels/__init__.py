"""Kernels of brakebench.runtime: the fused lockstep cycle (see brakebench.jit)."""
