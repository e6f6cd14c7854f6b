"""The bench process: the control loop in its own interpreter, and the client to drive it.

Use :class:`brakebench.runtime.client.BenchClient`; everything else is the process's inside.
"""
