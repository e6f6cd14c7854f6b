"""Kernels of brakebench.runtime: the fused lockstep cycle over the other kernel modules (brakebench.jit)."""
