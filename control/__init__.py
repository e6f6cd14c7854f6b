"""brakebench.control — the paper's mathematics (pure, vectorised numpy) and the control loop.

Everything in this package except :mod:`brakebench.control.loop` is free of I/O, clocks and threads.
"""
