"""Device layer: the register map (``brakebench.device.registers``) and the rig interface."""
