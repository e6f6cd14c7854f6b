"""The cycle's FC23, compiled: the command, the amplifier and the reply, and the catch-up before
them, each one call.

A kernel module (:mod:`brakebench.jit`) over the same kernels the Python reply runs: the
amplifier (:mod:`.amplifier`), the sensors (:mod:`.sensors`), the device codec's words and
the plant's catch-up (:mod:`.plant`). :class:`brakebench.emulator.lane.CompiledLane`
holds its calls; the steps are those of the rig's interpreted reply
(``EmulatedRig.fc23_cycle``), in fewer calls:

* :func:`exchange`: from the command on -- the command decoded from the request, the
  amplifier's command and the read's tick, the status word, the input values and their words;
* :func:`lane`: the whole request -- the plant's catch-up to the request's time with the
  watchdog's trip, the closing tick, then :func:`exchange`'s steps.

Each returns (code, the amplifier's new state, the encoder counts). Code 0: the reply's
bytes are in ``buf``. Code 1: a value the compiled code does not compute or encode (past
int64, out of its signal's range, not finite): the amplifier's state is final, the caller
builds the reply interpreted from the same noise. Codes 2 and 3 (:func:`lane` only), with
the plant's arrays as they were and the amplifier's state unchanged: a step failed, or the
closing tick changed the brakes' output and the plant models no lag (the torque changes
outside a step); the caller serves the request interpreted from the start.
"""

from __future__ import annotations

import math

from brakebench.emulator.kernels.plant import (
    N_INPUT,
    N_OUT,
    N_PARAMS,
    N_PIECE,
    N_RES,
    N_SAVE,
    N_SENSE,
    N_STATE,
)

from brakebench.jit import kernel, link

amplifier = link("brakebench.emulator.kernels.amplifier", globals())
sensors = link("brakebench.emulator.kernels.sensors", globals())
codec = link("brakebench.device.kernels.codec", globals())
plant = link("brakebench.emulator.kernels.plant", globals())

N_VALUES = 16  #: the input values, in ``sensors.INPUT_NAMES`` order
#: the command's values, in the order the decoder's tables index them
CMD_NAMES = ("command", "heartbeat", "brake1_current_cmd_a", "brake2_current_cmd_a",
             "brake3_current_cmd_a", "brake4_current_cmd_a")


@kernel
def _raw(pdu, offset, crow, cscale, j):
    raw = codec.get_raw(pdu, offset + crow[j, 0], crow[j, 1], crow[j, 2] != 0)
    return raw if cscale[j] == 1.0 else raw * cscale[j]


@kernel
def exchange(pdu, offset, crow, cscale, now, a, c, lockstep, sv, sensor, late, counter, noisy,
             gx, gy, rows, scales, vals, buf):
    """From the command on: the command decoded from ``pdu`` (its words from byte ``offset``;
    ``crow``, ``cscale``: per value of :data:`CMD_NAMES`, (byte offset, dtype code, low word
    first) and scale), the amplifier's command and tick at ``now`` (state ``a``, inputs
    ``c``), then the input values of the state whose sensor values are ``sv`` (the plant's
    sense: brake-shaft angles, hand force, coil currents, plant time) into ``vals`` and their
    words into ``buf`` (tables ``rows``, ``scales``). ``sensor``: (counts per revolution, the
    force sensor's bias x, y and quantum (0: none)); ``late``, ``counter``: the rig's
    counters; ``noisy``, ``gx``, ``gy``: the force sensor's drawn noise."""
    bits = int(_raw(pdu, offset, crow, cscale, 0))
    hb = int(_raw(pdu, offset, crow, cscale, 1))
    a, _, _ = amplifier.command(a, c, bits, hb, (_raw(pdu, offset, crow, cscale, 2),
                                                 _raw(pdu, offset, crow, cscale, 3),
                                                 _raw(pdu, offset, crow, cscale, 4),
                                                 _raw(pdu, offset, crow, cscale, 5)), now)
    a = amplifier.tick(a, c, now)  # the read's
    status, faults, echo = amplifier.report(a, c, lockstep)
    ok, v, counts = sensors.reading(
        status, faults, echo, late, counter, sv[10], sv[4], sv[5], (sv[0], sv[1], sv[2], sv[3]),
        (sv[6], sv[7], sv[8], sv[9]), sensor, noisy, gx, gy, 0, (0, 0, 0, 0))
    if not ok:
        return 1, a, counts
    (vals[0], vals[1], vals[2], vals[3], vals[4], vals[5], vals[6], vals[7], vals[8], vals[9],
     vals[10], vals[11], vals[12], vals[13], vals[14], vals[15]) = v
    return codec.encode_into(vals, rows, scales, buf), a, counts


@kernel
def _drive(a, inp):
    """The amplifier's output into the plant's coil currents."""
    inp[1], inp[2], inp[3], inp[4] = amplifier.output(a)


@kernel
def lane(P, S, inp, out, pc, save, res, keep, wall, late_after, dt, coarse_s, t0, lag, pdu,
         offset, crow, cscale, now, a, c, sensor, late, counter, noisy, gx, gy, rows, scales,
         vals, buf):
    """The whole request: the rig's catch-up to plant time ``wall`` (the plant's compiled
    catch-up on ``P`` .. ``res``, the watchdog ticked where it trips, at ``t0`` + the step's
    start; backlog beyond ``late_after`` in steps of up to ``coarse_s``), its closing tick at
    ``now``, then :func:`exchange` (realtime: ``lockstep`` False). ``keep``: room for the
    plant's arrays as they were; ``res[0]``, ``res[1]``: steps run and of them late;
    ``late``, ``counter``: the rig's counters before the catch-up."""
    keep[:N_STATE] = S
    keep[N_STATE:] = out
    a0 = a
    trip_at = amplifier.watchdog_due(a, c) - t0
    ran = 0
    nlate = 0
    while True:
        _drive(a, inp)
        plant.catch_up(P, S, inp, out, pc, wall, trip_at, late_after, dt, coarse_s, save, res)
        if res[3] != 0.0:
            S[:] = keep[:N_STATE]
            out[:] = keep[N_STATE:]
            return 2, a0, (0, 0, 0, 0)
        ran += int(res[0])
        nlate += int(res[1])
        if res[2] == 0.0:
            break
        a = amplifier.tick(a, c, t0 + res[N_RES + 10])
        trip_at = math.inf
    before = amplifier.output(a)
    a = amplifier.tick(a, c, now)
    if not lag and amplifier.output(a) != before:
        S[:] = keep[:N_STATE]
        out[:] = keep[N_STATE:]
        return 3, a0, (0, 0, 0, 0)
    res[0] = ran
    res[1] = nlate
    return exchange(pdu, offset, crow, cscale, now, a, c, False, res[N_RES:], sensor,
                    late + nlate, counter + ran, noisy, gx, gy, rows, scales, vals, buf)


def warm_up() -> None:
    """Compile (or load from the cache) :func:`exchange` and :func:`lane` on the types the rig
    passes (a wall of -inf: no plant step; tables of no signal: no words)."""
    import numpy as np

    a = amplifier.IDLE
    c = (3.0, 3.0, 3.0, 3.0, True, 0.05, False, False)
    crow, cscale = np.zeros((6, 3), dtype=np.int64), np.ones(6)
    rows, scales = np.zeros((0, 4), dtype=np.int64), np.zeros(0)
    vals, buf = np.zeros(N_VALUES), np.zeros(2, dtype=np.uint8)
    pdu = bytes(22)
    res = np.zeros(N_RES + N_SENSE)
    sensor = (20000.0, 0.0, 0.0, 0.0)
    exchange(pdu, 10, crow, cscale, 0.0, a, c, False, res[N_RES:], sensor, 0, 0, False, 0.0,
             0.0, rows, scales, vals, buf)
    lane(np.zeros(N_PARAMS), np.zeros(N_STATE), np.zeros(N_INPUT), np.zeros(N_OUT),
         np.empty((0, N_PIECE)), np.empty(N_SAVE), res, np.empty(N_SAVE), -math.inf, 0.05,
         2.5e-4, 1e-3, 0.0, False, pdu, 10, crow, cscale, 0.0, a, c, sensor, 0, 0, False, 0.0,
         0.0, rows, scales, vals, buf)
