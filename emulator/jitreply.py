"""The cycle's reply in one compiled call: the input values of a realtime rig's present state
and the input span's words, as the reply PDU's bytes.

:meth:`brakebench.emulator.rig.EmulatedRig.fc23_cycle` answers the cycle's FC23 after a
compiled catch-up (:func:`.jitplant.catch_up`), whose final state's sensor values
(:func:`.jitplant.sense`) are in an array already. In Python the reply is then built value by
value (``EmulatedRig._input_values``: encoder counts, force reading, currents, counters) and
encoded (``SpanCodec.encode_bytes``). :func:`reply` does both in one call: the same operations
on the same floats, and each signal's word(s) as the span codec writes them (big-endian,
word order, int16/uint16/int32/uint32/float32, scale). ``tests/test_emulator_lane.py`` checks
the replies byte for byte against the Python path.

The force sensor's noise is drawn by the caller from the rig's ``random.Random`` (the same
draws, in the same order, as :func:`.sensors.force_of`) and passed in. A value the compiled
encoder does not take (out of its signal's range, not finite) makes :func:`reply` return a
non-zero code before writing anything; the caller then builds the reply in Python from the
same noise.
"""

from __future__ import annotations

import math

import numpy as np
from brakebench.device.codec import _FLOAT_MAX
from brakebench.device.signals import DType, WordOrder

from .jitplant import _njit, available, entry_point

__all__ = ["available", "entry_point", "layout", "reply"]

#: dtype codes of the layout
_CODES = {DType.INT16: 0, DType.UINT16: 1, DType.INT32: 2, DType.UINT32: 3, DType.FLOAT32: 4}
N_VALUES = 16  #: the input values, in ``rig._INPUT_NAMES`` order
TWO_PI = 2.0 * math.pi  # sensors.TWO_PI (the tests check they are equal)


def layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, int]:
    """The encoder's tables for ``codec`` (a :class:`~brakebench.device.spancodec.SpanCodec`
    over a span that holds exactly the signals ``names``): per signal, (index in ``names``,
    byte offset in the span, dtype code, low word first) and its scale; and the span's bytes."""
    rows, scales = [], []
    for s in codec.signals:
        rows.append((names.index(s.name), 2 * (s.address - codec.span.address), _CODES[s.dtype],
                     int(s.words == 2 and s.word_order is WordOrder.LOW_FIRST)))
        scales.append(float(s.scale))
    return (np.array(rows, dtype=np.int64), np.array(scales, dtype=np.float64),
            2 * codec.span.count)


@_njit
def _put(buf, at, u, nbytes, low_first):
    """The unsigned ``u`` as ``nbytes`` big-endian bytes at ``at`` (a 32-bit value with its
    low word first if ``low_first``)."""
    if nbytes == 2:
        buf[at] = (u >> 8) & 0xFF
        buf[at + 1] = u & 0xFF
        return
    hi, lo = (u >> 16) & 0xFFFF, u & 0xFFFF
    if low_first:
        hi, lo = lo, hi
    buf[at] = hi >> 8
    buf[at + 1] = hi & 0xFF
    buf[at + 2] = lo >> 8
    buf[at + 3] = lo & 0xFF


@_njit
def _whole(x):
    """Python's round(x) as a float: half to even, and 0.0 for -0.5..-0.0 (an int has no
    negative zero)."""
    r = np.rint(x)
    return 0.0 if r == 0.0 else r


@_njit
def _count(b, cpr):
    """sensors.counts_of for one angle: round(b * cpr / 2 pi), half to even."""
    return np.rint(b * cpr / TWO_PI)


@_njit
def reply(sv, cpr, status, faults, heartbeat, late, counter, bias_x, bias_y, noisy, gx, gy,
          resolution, rows, scales, vals, counts, buf):
    """The input values of the state whose sensor values are ``sv`` (:func:`.jitplant.sense`)
    into ``vals`` (``rig._INPUT_NAMES`` order), the encoder counts before wrapping into
    ``counts``, and the span's words as bytes into ``buf`` (gaps zero).

    ``status``, ``faults``, ``heartbeat``: the amplifier's, after the command; ``late``,
    ``counter``: the rig's late-step and sample counters modulo 2**32; ``noisy``: add the
    drawn noise ``gx``, ``gy`` [N]; ``resolution``: the force quantum [N] (0: none).
    Returns 0, or 1 (nothing written to ``buf``) for a value the encoder does not take."""
    fx = sv[4] + bias_x
    fy = sv[5] + bias_y
    if noisy:
        fx += gx
        fy += gy
    if resolution > 0:
        rx, ry = fx / resolution, fy / resolution
        if not (math.isfinite(rx) and math.isfinite(ry)):
            return 1  # Python's round() raises here
        fx, fy = _whole(rx) * resolution, _whole(ry) * resolution
    vals[0] = status
    vals[1] = faults
    vals[2] = heartbeat
    vals[3] = late
    vals[4] = counter
    us = np.rint(sv[10] * 1e6)
    if not abs(us) < 2.0**62:
        return 1
    vals[5] = float(int(us) % 4294967296)
    vals[6] = fx if math.isfinite(fx) else 0.0
    vals[7] = fy if math.isfinite(fy) else 0.0
    for i in range(4):
        c = _count(sv[i], cpr)
        if not abs(c) < 2.0**62:
            return 1
        k = int(c)
        counts[i] = k
        vals[8 + i] = float((k + 2147483648) % 4294967296 - 2147483648)
        cur = sv[6 + i]
        vals[12 + i] = 65.535 if 65.535 < cur else cur  # min(cur, 65.535): NaN stays
    n = rows.shape[0]
    for j in range(n):  # check every value first: nothing written unless all encode
        v = vals[rows[j, 0]]
        code = rows[j, 2]
        if code == 4:
            if not -_FLOAT_MAX <= v <= _FLOAT_MAX:
                return 1
        else:
            x = np.rint(v) if scales[j] == 1.0 else np.rint(v / scales[j])
            if not math.isfinite(x):
                return 1
            if code == 0:
                lo, hi = -32768.0, 32767.0
            elif code == 1:
                lo, hi = 0.0, 65535.0
            elif code == 2:
                lo, hi = -2147483648.0, 2147483647.0
            else:
                lo, hi = 0.0, 4294967295.0
            if not lo <= x <= hi:
                return 1
    buf[:] = 0
    for j in range(n):
        v = vals[rows[j, 0]]
        at, code, low_first = rows[j, 1], rows[j, 2], rows[j, 3] != 0
        if code == 4:
            u = np.int64(np.array([v], dtype=np.float32).view(np.uint32)[0])
            _put(buf, at, u, 4, low_first)
            continue
        x = np.int64(np.rint(v) if scales[j] == 1.0 else np.rint(v / scales[j]))
        if code == 0:
            _put(buf, at, x & 0xFFFF, 2, False)
        elif code == 1:
            _put(buf, at, x, 2, False)
        else:
            _put(buf, at, x & 0xFFFFFFFF, 4, low_first)
    return 0
