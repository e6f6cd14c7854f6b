"""Modbus protocol errors: what the emulator answers a request it refuses.

The bottom of the emulator's Modbus layer: the register image (:mod:`.image`), the rig
(:mod:`.rig`) and the servers (:mod:`.modbus_tcp`, :mod:`.profileserver`) raise or answer
these; nothing here knows any of them.
"""

from __future__ import annotations

#: Modbus exception codes
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_BUSY, GATEWAY_TARGET = 1, 2, 3, 6, 0x0B


class ModbusError(Exception):
    """A request the emulator refuses; ``code`` is the Modbus exception code."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def exception_pdu(fc: int, code: int) -> bytes:
    """The exception response PDU to function ``fc``."""
    return bytes((fc | 0x80, code))
