"""What the rig's sensors report about a plant state, written once.

A kernel module (:mod:`brakebench.jit`): the rig's Python reply (interpreted) and the compiled
FC23 lane (:mod:`.reply`) compute the input image's values with :func:`reading`.

* Encoders on the four brake shafts: the brake-shaft angle theta_B (Eqs. 10-11), absolute,
  quantised to ``Design.limits.encoder_counts_per_rev`` (count 0 = theta_B 0; rounding to the
  nearest count, half to even); the register holds the count wrapped to int32.
* Force sensor on the handle: the force of the hand on the handle, plus a bias, Gaussian noise
  (``fidelity.sensor_noise``; drawn by the caller from the rig's ``random.Random``, x first,
  so that a seed reproduces a run bit for bit) and quantisation (``PlantConfig``).
* Brake currents: the coil current behind the torque now (lag included), T_i / k_t,i, capped
  at the register's 65.535 A.

Interpreted, an integer is Python's (unbounded) and ``round`` raises on a value that is not
finite, as the rig has always answered. Compiled, an integer is int64: :func:`reading` then
says ``ok`` False for a value past that range, and the caller computes it interpreted.
"""

from __future__ import annotations

import math

from brakebench.jit import is_interpreted, kernel

TWO_PI = 2.0 * math.pi
CURRENT_CAP_A = 65.535  #: the largest current the current registers carry
#: compiled: integers are int64, and a value beyond this is left to the interpreted code
BOUNDED = not is_interpreted(globals())
_BIG = 2.0**62
#: the input signals, in the order of :func:`reading`'s values
INPUT_NAMES = ("status", "faults", "heartbeat_echo", "late_steps", "sample_counter",
               "plant_time_us", "force_x_n", "force_y_n",
               *(f"encoder{i}_counts" for i in (1, 2, 3, 4)),
               *(f"brake{i}_current_a" for i in (1, 2, 3, 4)))


@kernel
def turns(b0, b1, b2, b3, cpr):
    """Encoder counts of the brake-shaft angles ``b0..b3`` [rad] at ``cpr`` counts per
    revolution, before rounding."""
    return b0 * cpr / TWO_PI, b1 * cpr / TWO_PI, b2 * cpr / TWO_PI, b3 * cpr / TWO_PI


@kernel
def angle(count, cpr):
    """The brake-shaft angle [rad] of an encoder count."""
    return count * TWO_PI / cpr


@kernel
def current(torque, kt):
    """The coil current [A] behind brake torque ``torque`` [N m] at torque constant ``kt``."""
    return torque / kt if kt > 0 else 0.0


@kernel
def force(hfx, hfy, bias_x, bias_y, noisy, gx, gy, resolution):
    """The force sensor's reading (fx, fy) [N] of the hand's force (``hfx``, ``hfy``): bias,
    the drawn noise (``gx``, ``gy``; only when ``noisy``) and quantisation to ``resolution``
    (0: none). ``ok`` first: False (compiled) where the quantum count is past int64."""
    fx = hfx + bias_x
    fy = hfy + bias_y
    if noisy:
        fx += gx
        fy += gy
    if resolution > 0:
        rx, ry = fx / resolution, fy / resolution
        if BOUNDED and not (abs(rx) < _BIG and abs(ry) < _BIG):
            return False, fx, fy
        fx, fy = round(rx) * resolution, round(ry) * resolution
    return True, fx, fy


@kernel
def reading(status, faults, heartbeat, late, counter, t_s, hfx, hfy, b, cur, sensor, noisy,
            gx, gy, mask, frozen):
    """The input image's values (:data:`INPUT_NAMES` order) before encoding, and the absolute
    encoder counts behind them: (ok, values, counts).

    ``status``, ``faults``, ``heartbeat``: the amplifier's; ``late``, ``counter``: the rig's
    late-step and sample counters; ``t_s``: plant time; ``hfx``, ``hfy``: the hand's force;
    ``b``: the four brake-shaft angles [rad]; ``cur``: the four coil currents [A]; ``sensor``:
    (encoder counts per revolution, the force sensor's bias x, y [N] and resolution [N]);
    ``noisy``, ``gx``, ``gy``: the force sensor's drawn noise (:func:`force`); ``mask``:
    frozen encoders (bit i: encoder i+1 reports ``frozen[i]``, its count when it froze).
    ``ok`` False (compiled only): a value past int64, nothing else is meaningful."""
    cpr, bias_x, bias_y, resolution = sensor
    ok, fx, fy = force(hfx, hfy, bias_x, bias_y, noisy, gx, gy, resolution)
    b0, b1, b2, b3 = b
    i0, i1, i2, i3 = cur
    x0, x1, x2, x3 = turns(b0, b1, b2, b3, cpr)
    us = t_s * 1e6
    if BOUNDED and not (ok and abs(x0) < _BIG and abs(x1) < _BIG and abs(x2) < _BIG
                        and abs(x3) < _BIG and abs(us) < _BIG):
        return False, (0, 0, 0, 0, 0, 0, 0.0, 0.0, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0), (0, 0, 0, 0)
    k0, k1, k2, k3 = round(x0), round(x1), round(x2), round(x3)
    if mask:
        k0 = frozen[0] if mask & 1 else k0
        k1 = frozen[1] if mask & 2 else k1
        k2 = frozen[2] if mask & 4 else k2
        k3 = frozen[3] if mask & 8 else k3
    cap = CURRENT_CAP_A
    return True, (
        status, faults, heartbeat, late % 4294967296, counter % 4294967296,
        round(us) % 4294967296,
        fx if math.isfinite(fx) else 0.0, fy if math.isfinite(fy) else 0.0,
        (k0 + 2147483648) % 4294967296 - 2147483648, (k1 + 2147483648) % 4294967296 - 2147483648,
        (k2 + 2147483648) % 4294967296 - 2147483648, (k3 + 2147483648) % 4294967296 - 2147483648,
        cap if cap < i0 else i0, cap if cap < i1 else i1,  # min(i, cap): NaN stays NaN
        cap if cap < i2 else i2, cap if cap < i3 else i3,
    ), (k0, k1, k2, k3)


def warm_up() -> None:
    """Each entry point once, on the types the compiled lane passes."""
    reading(1, 0, 1, 0, 0, 0.5, 1.0, 2.0, (0.1, 0.2, 0.3, 0.4), (0.0, 0.1, 0.2, 0.3),
            (20000.0, 0.0, 0.0, 0.0), False, 0.0, 0.0, 0, (0, 0, 0, 0))
    angle(1, 20000.0)
    current(0.1, 0.2)
