"""The plant emulator: a Modbus TCP server that behaves like the 5-bar brake rig."""
