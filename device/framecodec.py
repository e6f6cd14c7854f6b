"""The cycle's FC23 codec of one device: the command's values into the request's bytes, the
reply's bytes into a :class:`~brakebench.device.protocol.SensorFrame`, one compiled call each.

:meth:`brakebench.device.modbus.ModbusDevice.exchange` does this once per cycle with
:func:`~.kernels.codec.encode_command` (the command's clamp and the span's words as bytes) and
:func:`~.kernels.codec.decode_frame` (the input span's values, the encoder counts and the
plant time unwrapped, the frame's values as one tuple): the formulas of the register codec,
compiled. A command value the encoder does not take (out of its signal's range, not finite)
makes ``encode`` return 1 before writing; the caller then encodes it through the span codec,
which says what is wrong.
"""

from __future__ import annotations

import numpy as np

from brakebench import jit

from . import codec
from .kernels import codec as _k
from .spancodec import CMD_CANON, IN_CANON

__all__ = ["DeviceCodec", "available"]


def available() -> bool:
    """Whether the codec runs compiled here (numba present and not disabled)."""
    return jit.available()


class DeviceCodec:
    """The compiled codec of one device: its tables, the unwrapping state and the two calls.

    ``encode(bits, heartbeat, c0, c1, c2, c3, body)`` writes the command's span into ``body``
    (a uint8 array) and returns 0, or 1 where the span codec must encode it;
    ``decode(pdu, offset)`` returns the frame's fields (a tuple in ``SensorFrame`` order)."""

    __slots__ = ("_crow", "_cscale", "_body_bytes", "_cmax", "_cvals", "_irow", "_iscale",
                 "_reply_bytes", "st", "_sign", "_scale", "_off", "_fs", "_enc", "_dec")

    def __init__(self, cmd_codec, in_codec, profile, scale: float):
        self._crow, self._cscale, self._body_bytes = _k.layout(cmd_codec, CMD_CANON)
        self._cmax = np.array([float(m) for m in profile.current_max_a], dtype=np.float64)
        self._cvals = np.zeros(len(CMD_CANON))
        self._irow, self._iscale = _k.read_layout(in_codec, IN_CANON)
        self._reply_bytes = 9 + 2 * in_codec.span.count  # MBAP, function, byte count, words
        self.st = np.zeros(_k.N_UNWRAP, dtype=np.int64)
        self._sign = np.array([int(s) for s in profile.encoder_sign], dtype=np.int64)
        self._scale = float(scale)
        self._off = np.array([float(o) for o in profile.encoder_offset_rad], dtype=np.float64)
        self._fs = np.array([float(f) for f in profile.force_scale], dtype=np.float64)
        self._enc = self._dec = None

    def prepare(self) -> None:
        """Compile (or load from numba's cache) both calls and look up their entry points
        now, so that the first cycle does not (a load from the cache takes ~0.5 s)."""
        if self._enc is None:
            codec.prepare()
            self._enc = _resolve(_k.encode_command, (
                0, 0, 0.0, 0.0, 0.0, 0.0, self._cmax, self._crow, self._cscale, self._cvals,
                np.zeros(self._body_bytes, dtype=np.uint8)), copy=10)
        if self._dec is None:
            self._dec = _resolve(_k.decode_frame, (
                np.zeros(self._reply_bytes, dtype=np.uint8), 9, self._irow, self._iscale,
                self.st, self._sign, self._scale, self._off, self._fs), copy=4)

    def reset(self) -> None:
        """Forget the previous frame (a new connection: the next counts start afresh)."""
        self.st[:] = 0

    def encode(self, bits: int, heartbeat: int, c0, c1, c2, c3, body: np.ndarray) -> int:
        if self._enc is None:
            self.prepare()
        return self._enc(bits, heartbeat, c0, c1, c2, c3, self._cmax, self._crow,
                         self._cscale, self._cvals, body)

    def decode(self, pdu: np.ndarray, offset: int) -> tuple:
        if self._dec is None:
            self.prepare()
        return self._dec(pdu, offset, self._irow, self._iscale, self.st, self._sign,
                         self._scale, self._off, self._fs)


def _resolve(fn, args: tuple, copy: int):
    """The entry point of the compiled ``fn`` for ``args``' types (:func:`brakebench.jit.
    entry_point`), compiled or loaded first (on a copy of ``args[copy]``, the array it
    writes)."""
    fn(*args[:copy], args[copy].copy(), *args[copy + 1:])
    return jit.entry_point(fn, args)


def compiled_functions() -> list:
    """The compiled calls a device's first exchange needs (for a compile notice)."""
    return jit.dispatchers((_k.__name__,))
