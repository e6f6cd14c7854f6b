"""The realtime lane of the cycle's FC23 as compiled calls, in three layers.

:meth:`brakebench.emulator.rig.EmulatedRig.fc23_cycle` answers the bench's one request per
cycle. In Python that is the catch-up (``advance_to``), the command decoded and applied
(``Amplifier.command``, ``tick``), the input values built one by one
(``EmulatedRig._input_values``) and encoded (``SpanCodec.encode_bytes``). Here:

* :func:`reply`: the input values of a state whose sensor values :func:`.jitplant.sense`
  wrote, and the input span's words as the reply's bytes (big-endian, either word order,
  int16/uint16/int32/uint32/float32, scale: the words the span codec writes);
* :func:`exchange`: from the command on -- the command decoded from the request, the
  amplifier's command and the read's tick, the status word, then :func:`reply`;
* :func:`lane`: the whole request -- the compiled catch-up with the watchdog's trip and
  ``advance_to``'s closing tick, then :func:`exchange`'s steps.

Each is the same operations on the same floats as the Python code;
``tests/test_emulator_lane.py`` checks replies, states and the amplifier byte for byte and
field for field. The force sensor's noise is drawn by the caller from the rig's
``random.Random`` (the same draws, in the same order, as :func:`.sensors.force_of`) and
passed in. A value the compiled encoder does not take (out of its signal's range, not
finite) makes :func:`reply` return a non-zero code before writing the reply; the caller then
builds it in Python from the same noise.
"""

from __future__ import annotations

import math

import numpy as np
from brakebench.device.jitcodec import encode_into, get_raw, layout, where
from brakebench.device.signals import CommandBits, DType, FaultBits, StatusBits

from .jitplant import N_RES, N_SAVE, N_STATE, _njit, available, catch_up, entry_point
from .sensors import TWO_PI

__all__ = ["available", "command_layout", "entry_point", "exchange", "lane", "layout", "reply"]

N_VALUES = 16  #: the input values, in ``rig._INPUT_NAMES`` order


_ENABLE, _RESET = int(CommandBits.ENABLE), int(CommandBits.FAULT_RESET)
_F_WATCHDOG, _F_OVER = int(FaultBits.WATCHDOG), int(FaultBits.OVER_CURRENT)
_F_ESTOP, _F_AMP = int(FaultBits.ESTOP), int(FaultBits.AMPLIFIER)
_S_ENABLED, _S_FAULT = int(StatusBits.ENABLED), int(StatusBits.FAULT)
_S_ESTOP, _S_LOCKSTEP = int(StatusBits.ESTOP_INPUT), int(StatusBits.LOCKSTEP)
_S_ARMED = int(StatusBits.WATCHDOG_ARMED)

#: the command's values, in the order :func:`command_layout` indexes them
CMD_NAMES = ("command", "heartbeat", "brake1_current_cmd_a", "brake2_current_cmd_a",
             "brake3_current_cmd_a", "brake4_current_cmd_a")
#: the amplifier's state after :func:`exchange` (``amp``): faults, bits, the four commanded
#: currents [A], last heartbeat, armed, time of the last valid command [s]
N_AMP = 9
N_KEEP = N_SAVE  #: the plant's arrays as :func:`lane` found them


def command_layout(codec) -> tuple[np.ndarray, np.ndarray] | None:
    """The decoder's tables for the command span's ``codec``: per value of
    :data:`CMD_NAMES`, (byte offset in the span, dtype code, low word first) and its scale;
    None unless the codec holds exactly those values, the two words integers as they are and
    the currents floats (float32, or scaled), as Python's decoding gives them."""
    if sorted(codec.names) != sorted(CMD_NAMES):
        return None
    sig = [codec.signals[codec.index(name)] for name in CMD_NAMES]
    for name, s in zip(CMD_NAMES, sig, strict=True):
        if (s.dtype is DType.FLOAT32 or s.scale != 1.0) != name.startswith("brake"):
            return None
    return (np.array([where(codec, s) for s in sig], dtype=np.int64),
            np.array([float(s.scale) for s in sig], dtype=np.float64))


@_njit
def _tick(amp, now, estop, amp_fault, wd_on, wd_timeout):
    """Amplifier.tick on ``amp``: the fault inputs latch, the watchdog trips."""
    f = np.int64(amp[0])
    if estop:
        f |= _F_ESTOP
    if amp_fault:
        f |= _F_AMP
    if wd_on and amp[7] != 0.0 and now - amp[8] > wd_timeout:
        f |= _F_WATCHDOG
    amp[0] = float(f)


@_njit
def exchange(pdu, offset, crow, cscale, now, faults, bits, heartbeat, armed, last_valid,
             estop, amp_fault, wd_on, wd_timeout, cmax, lockstep, sv, cpr, late, counter,
             bias_x, bias_y, noisy, gx, gy, resolution, rows, scales, vals, counts, buf, amp):
    """The cycle's FC23 after a compiled catch-up, from the command to the reply: the command
    decoded from ``pdu`` (its words from byte ``offset``; tables of :func:`command_layout`),
    :meth:`.amplifier.Amplifier.command` and the read's :meth:`~.amplifier.Amplifier.tick` on
    the amplifier's state (``faults`` .. ``last_valid``; ``heartbeat`` -1 for none), then
    :func:`reply`. The amplifier's new state goes to ``amp`` (:data:`N_AMP`). Returns
    :func:`reply`'s code (the amplifier's state is final either way)."""
    amp[0] = float(faults)
    amp[1] = float(bits)
    amp[6] = float(heartbeat)
    amp[7] = 1.0 if armed else 0.0
    amp[8] = last_valid
    return _command_reply(amp, pdu, offset, crow, cscale, now, estop, amp_fault, wd_on,
                          wd_timeout, cmax, lockstep, sv, cpr, late, counter, bias_x, bias_y,
                          noisy, gx, gy, resolution, rows, scales, vals, counts, buf)


@_njit
def _command_reply(amp, pdu, offset, crow, cscale, now, estop, amp_fault, wd_on, wd_timeout,
                   cmax, lockstep, sv, cpr, late, counter, bias_x, bias_y, noisy, gx, gy,
                   resolution, rows, scales, vals, counts, buf):
    """:func:`exchange` on the amplifier's state as it stands in ``amp``."""
    v = np.empty(6)
    for j in range(6):
        raw = get_raw(pdu, offset + crow[j, 0], crow[j, 1], crow[j, 2] != 0)
        v[j] = raw if cscale[j] == 1.0 else raw * cscale[j]
    b = np.int64(v[0]) & (_ENABLE | _RESET)
    hb = np.int64(v[1])
    f = np.int64(amp[0])
    rising = (b & _RESET) != 0 and (np.int64(amp[1]) & _RESET) == 0
    valid = hb != np.int64(amp[6])
    amp[1] = float(b)
    amp[2], amp[3], amp[4], amp[5] = v[2], v[3], v[4], v[5]
    amp[6] = float(hb)
    if valid:
        amp[7] = 1.0
        amp[8] = now
    if rising:
        f &= (_F_ESTOP if estop else 0) | (_F_AMP if amp_fault else 0)
        amp[8] = now
    if v[2] > cmax[0] or v[3] > cmax[1] or v[4] > cmax[2] or v[5] > cmax[3]:
        f |= _F_OVER
    amp[0] = float(f)
    _tick(amp, now, estop, amp_fault, wd_on, wd_timeout)  # in command
    _tick(amp, now, estop, amp_fault, wd_on, wd_timeout)  # the read's
    f = np.int64(amp[0])
    status = 0
    if b & _ENABLE and f == 0:
        status |= _S_ENABLED
    if f:
        status |= _S_FAULT
    if estop:
        status |= _S_ESTOP
    if lockstep:
        status |= _S_LOCKSTEP
    if amp[7] != 0.0:
        status |= _S_ARMED
    return reply(sv, cpr, float(status), float(f), float(hb), late, counter, bias_x, bias_y,
                 noisy, gx, gy, resolution, rows, scales, vals, counts, buf)


@_njit
def _drive(amp, inp):
    """Amplifier.output_a of ``amp`` into the coil currents of ``inp``."""
    if amp[0] != 0.0 or (np.int64(amp[1]) & _ENABLE) == 0:
        inp[1], inp[2], inp[3], inp[4] = 0.0, 0.0, 0.0, 0.0
    else:
        inp[1], inp[2], inp[3], inp[4] = amp[2], amp[3], amp[4], amp[5]


@_njit
def lane(P, S, inp, out, pc, save, res, keep, wall, late_after, dt, coarse_s, t0, lag, pdu,
         offset, crow, cscale, now, faults, bits, c0, c1, c2, c3, heartbeat, armed, last_valid,
         estop, amp_fault, wd_on, wd_timeout, cmax, lockstep, cpr, late, counter, bias_x,
         bias_y, noisy, gx, gy, resolution, rows, scales, vals, counts, buf, amp):
    """The whole realtime lane of the cycle's FC23 in one call: ``EmulatedRig.advance_to``'s
    compiled catch-up to plant time ``wall`` (:func:`.jitplant.catch_up`, the watchdog ticked
    where it trips, at ``t0`` + the step's start) and its closing tick at ``now``, then
    :func:`_command_reply`. The amplifier's state goes in as ``faults`` .. ``last_valid``
    (commanded currents ``c0`` .. ``c3``) and out in ``amp``; ``late``, ``counter``: the
    rig's counters modulo 2**32 before the catch-up; ``res[0]``, ``res[1]``: steps run and of
    them late, ``res[4:]`` the sensor values of the final state.

    Returns :func:`reply`'s code (0, or 1: the caller builds the reply), or, with the plant's
    arrays as they were at the call: 2, a step failed; 3, the closing tick changed the
    brakes' output and the plant models no lag (the torque changes outside a step). The
    caller then serves the request in Python from the start."""
    keep[:N_STATE] = S
    keep[N_STATE:] = out
    amp[0] = float(faults)
    amp[1] = float(bits)
    amp[2], amp[3], amp[4], amp[5] = c0, c1, c2, c3
    amp[6] = float(heartbeat)
    amp[7] = 1.0 if armed else 0.0
    amp[8] = last_valid
    trip_at = math.inf  # Amplifier.watchdog_due_s - t0
    if wd_on and armed and (faults & _F_WATCHDOG) == 0:
        trip_at = (last_valid + wd_timeout) - t0
    ran = 0
    nlate = 0
    while True:
        _drive(amp, inp)
        catch_up(P, S, inp, out, pc, wall, trip_at, late_after, dt, coarse_s, save, res)
        if res[3] != 0.0:
            S[:] = keep[:N_STATE]
            out[:] = keep[N_STATE:]
            return 2
        ran += np.int64(res[0])
        nlate += np.int64(res[1])
        if res[2] == 0.0:
            break
        _tick(amp, t0 + res[N_RES + 10], estop, amp_fault, wd_on, wd_timeout)
        trip_at = math.inf
    _drive(amp, inp)
    b1, b2, b3, b4 = inp[1], inp[2], inp[3], inp[4]
    _tick(amp, now, estop, amp_fault, wd_on, wd_timeout)
    _drive(amp, inp)
    if not lag and (b1 != inp[1] or b2 != inp[2] or b3 != inp[3] or b4 != inp[4]):
        S[:] = keep[:N_STATE]
        out[:] = keep[N_STATE:]
        return 3
    res[0] = ran
    res[1] = nlate
    return _command_reply(amp, pdu, offset, crow, cscale, now, estop, amp_fault, wd_on,
                          wd_timeout, cmax, lockstep, res[N_RES:], cpr,
                          (late + nlate) % 4294967296, (counter + ran) % 4294967296, bias_x,
                          bias_y, noisy, gx, gy, resolution, rows, scales, vals, counts, buf)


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
    return encode_into(vals, rows, scales, buf)


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`exchange` and :func:`lane` for the default
    map now: a realtime rig with a hand builds its lane (``EmulatedRig._lane_function``)."""
    if not available():
        return
    from .server import build_rig

    rig = build_rig(mode="realtime", plant_engine="compiled", now_s=0.0, script={
        "hand": {"start_m": [0.28, 0.12], "segments": [{"kind": "hold", "duration_s": 1.0}]},
        "fidelity": {"level": "rigid"}})
    if rig._lane_jit is None or rig._lane_jit[4] is None:
        raise RuntimeError("jitreply.warm_up: the rig did not build its compiled lane")


if __name__ == "__main__":  # `python -m brakebench.emulator.jitreply`: fill numba's cache
    import time as _time

    _t = _time.perf_counter()
    warm_up()
    print(f"brakebench.emulator.jitreply: {'compiled' if available() else 'numba not installed'}"
          f" in {_time.perf_counter() - _t:.1f} s")
