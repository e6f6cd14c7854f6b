"""The brake amplifier's model, written once: command gating, comms watchdog, latched faults.

A kernel module (:mod:`brakebench.jit`): the Python amplifier
(:class:`brakebench.emulator.amplifier.Amplifier`, interpreted) and the compiled FC23 lane
(:mod:`.reply`) run these functions. Semantics are those of :mod:`brakebench.device.registers`:
a valid command is one whose heartbeat differs from the previous one; FAULT_RESET clears the
latched faults on its rising edge unless their cause persists (e-stop pressed, injected
amplifier fault); the watchdog arms on the first valid command; with any fault latched, or
ENABLE clear, every coil current is zero.

The amplifier is two tuples, passed in and returned (nothing is kept here):

* its **state** ``a``: (faults, command bits, the four commanded currents [A], the last
  heartbeat (-1: none yet), armed, time of the last valid command [s]);
* its **inputs** ``c``: (the four current limits [A], watchdog on, watchdog timeout [s],
  e-stop input, amplifier-fault input), which change only by configuration or injection.

Time is passed in (seconds, any monotonic origin).
"""

from __future__ import annotations

import math

from brakebench.device.signals import CommandBits, FaultBits, StatusBits

from brakebench.jit import kernel

ENABLE = int(CommandBits.ENABLE)
RESET = int(CommandBits.FAULT_RESET)
F_WATCHDOG = int(FaultBits.WATCHDOG)
F_OVER = int(FaultBits.OVER_CURRENT)
F_ESTOP = int(FaultBits.ESTOP)
F_AMP = int(FaultBits.AMPLIFIER)
S_ENABLED = int(StatusBits.ENABLED)
S_FAULT = int(StatusBits.FAULT)
S_ESTOP = int(StatusBits.ESTOP_INPUT)
S_LOCKSTEP = int(StatusBits.LOCKSTEP)
S_ARMED = int(StatusBits.WATCHDOG_ARMED)

#: the state of an amplifier that has had no command
IDLE = (0, 0, 0.0, 0.0, 0.0, 0.0, -1, False, 0.0)


@kernel
def tick(a, c, now):
    """The state at ``now``: the fault inputs latch, the watchdog trips (on, armed, no valid
    command for longer than its timeout)."""
    f = a[0]
    g = f
    if c[6]:  # e-stop input
        g |= F_ESTOP
    if c[7]:  # amplifier-fault input
        g |= F_AMP
    if c[4] and a[7] and now - a[8] > c[5]:
        g |= F_WATCHDOG
    if g == f:
        return a
    return (g, a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8])


@kernel
def command(a, c, bits, heartbeat, cur, now):
    """A command at ``now`` (``cur``: the four commanded currents [A]): (the new state, valid
    (the heartbeat changed: feeds the watchdog, steps a lockstep plant), a fault reset done
    (its rising edge))."""
    f = a[0]
    armed = a[7]
    last_valid = a[8]
    bits &= ENABLE | RESET
    rising = (bits & RESET) != 0 and (a[1] & RESET) == 0
    valid = heartbeat != a[6]
    if valid:
        armed = True
        last_valid = now
    if rising:
        f &= (F_ESTOP if c[6] else 0) | (F_AMP if c[7] else 0)
        last_valid = now
    c0, c1, c2, c3 = cur
    if c0 > c[0] or c1 > c[1] or c2 > c[2] or c3 > c[3]:
        # a real amplifier trips on an over-current demand; releasing is the safe side
        f |= F_OVER
    return tick((f, bits, c0, c1, c2, c3, heartbeat, armed, last_valid), c, now), valid, rising


@kernel
def output(a):
    """The coil currents actually driven [A]."""
    if a[0] or not a[1] & ENABLE:
        return (0.0, 0.0, 0.0, 0.0)
    return (a[2], a[3], a[4], a[5])


@kernel
def report(a, c, lockstep):
    """What the input image reports of the amplifier: (status word
    (:class:`~brakebench.device.signals.StatusBits`), faults, heartbeat echo (0 before the
    first command))."""
    f = a[0]
    s = 0
    if a[1] & ENABLE and not f:
        s |= S_ENABLED
    if f:
        s |= S_FAULT
    if c[6]:
        s |= S_ESTOP
    if lockstep:
        s |= S_LOCKSTEP
    if a[7]:
        s |= S_ARMED
    hb = a[6]
    return s, f, hb if hb > 0 else 0


@kernel
def watchdog_due(a, c):
    """When the watchdog trips unless a valid command comes first [s] (inf when it is off, not
    armed, or already tripped)."""
    if not c[4] or not a[7] or a[0] & F_WATCHDOG:
        return math.inf
    return a[8] + c[5]


def warm_up() -> None:
    """Each entry point once, on the types the compiled lane passes."""
    c = (3.0, 3.0, 3.0, 3.0, True, 0.05, False, False)
    a, _, _ = command(IDLE, c, 1, 1, (0.5, 0.0, 0.0, 0.0), 0.0)
    a = tick(a, c, 0.01)
    output(a)
    report(a, c, False)
    watchdog_due(a, c)
