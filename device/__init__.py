"""Device layer: the register map (``device.registers``) and the rig interface."""
