"""The velocity estimator's ``diff`` and ``lowpass`` filters, written once (a kernel module,
:mod:`brakebench.jit`); the theory and the ``window`` filter are in
:mod:`brakebench.control.estimator`.

The state of four channels is one tuple (:func:`start`): kind (0 diff, 1 lowpass),
ω_c = −2π f_c, samples seen (0, 1, 2: at least two), the last sample's time, its four angles,
the four velocities, the Δt of α (NaN: none yet) and α = 1 − exp(ω_c Δt). Fewer channels
are padded to four, more are taken four at a time (:class:`~brakebench.control.estimator.
VelocityEstimator`).
"""

from __future__ import annotations

import math

from brakebench.jit import kernel

N_STATE = 14
S_V = 8  #: index of the first velocity in the state


def start(lowpass: bool, cutoff_hz: float):
    """The state of four channels before their first sample."""
    return (1.0 if lowpass else 0.0, -2.0 * math.pi * cutoff_hz, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, math.nan, 0.0)


@kernel
def estimate(X, t_s, angles):
    """(new state, updated): the state after the sample ``angles`` (four) taken at ``t_s``;
    the state unchanged and False for a sample whose time did not advance."""
    kind, wc, seen, t0, y0, y1, y2, y3, v0, v1, v2, v3, adt, alpha = X
    if seen > 0.0 and not t_s > t0:
        return X, False
    b0, b1, b2, b3 = angles
    if seen == 0.0:
        return (kind, wc, 1.0, t_s, b0, b1, b2, b3, v0, v1, v2, v3, adt, alpha), True
    dt = t_s - t0
    if kind == 1.0:
        if not dt == adt:  # α depends only on Δt (NaN, no α yet, compares unequal)
            alpha = 1.0 - math.exp(wc * dt)
            adt = dt
        # v += α (raw − v) with raw = (θ_k − θ_{k−1}) / Δt, channel by channel
        v0 = v0 + alpha * ((b0 - y0) / dt - v0)
        v1 = v1 + alpha * ((b1 - y1) / dt - v1)
        v2 = v2 + alpha * ((b2 - y2) / dt - v2)
        v3 = v3 + alpha * ((b3 - y3) / dt - v3)
    else:  # the backward difference
        v0 = (b0 - y0) / dt
        v1 = (b1 - y1) / dt
        v2 = (b2 - y2) / dt
        v3 = (b3 - y3) / dt
    return (kind, wc, 2.0, t_s, b0, b1, b2, b3, v0, v1, v2, v3, adt, alpha), True


def warm_up() -> None:
    """Compile the entry point on the state the compiled step passes."""
    X = start(True, 150.0)
    X, _ = estimate(X, 0.0, (1.0, 2.0, 0.5, -0.5))
    estimate(X, 1e-3, (1.0, 2.0, 0.5, -0.5))
