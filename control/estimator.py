"""Brake-shaft velocity estimation from encoder angles (the loop's only velocity source).

Encoders give quantised angles; differentiating them is noisy, filtering it adds lag. Three
configurable estimators (all timed by the plant's own sample time, never the wall clock):

* ``diff`` — backward difference (θ_k − θ_{k−1}) / Δt: no lag beyond half a sample, noisiest;
* ``window`` — (θ_k − θ_{k−n}) / (t_k − t_{k−n}): averages over n samples, lag ≈ n/2 samples;
* ``lowpass`` — the backward difference through a first-order low-pass at ``cutoff_hz``
  (α = 1 − exp(−2π f_c Δt)), lag ≈ 1/(2π f_c).

``bench/bench_loop.py`` measures noise against lag for each. The estimator is a small stateful
object (one per loop); ``update`` returns None for a sample whose time did not advance.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

FILTER_KINDS = ("diff", "window", "lowpass")


@dataclass(frozen=True, slots=True)
class VelocityFilter:
    kind: str = "lowpass"
    cutoff_hz: float = 150.0  #: for ``lowpass``
    window: int = 4  #: samples, for ``window``

    def __post_init__(self) -> None:
        if self.kind not in FILTER_KINDS:
            raise ValueError(f"velocity_filter.kind: must be one of {list(FILTER_KINDS)},"
                             f" got {self.kind!r}")
        if not (math.isfinite(self.cutoff_hz) and 0.1 <= self.cutoff_hz <= 1e4):
            raise ValueError(f"velocity_filter.cutoff_hz: must be in [0.1, 1e4] Hz,"
                             f" got {self.cutoff_hz!r}")
        if not 1 <= self.window <= 256:
            raise ValueError(f"velocity_filter.window: must be in [1, 256] samples,"
                             f" got {self.window!r}")


    @property
    def spec(self) -> str:
        """The ``kind:param`` text form (``diff``, ``window:4``, ``lowpass:150``)."""
        if self.kind == "diff":
            return "diff"
        if self.kind == "window":
            return f"window:{self.window}"
        return f"lowpass:{self.cutoff_hz:g}"


def parse_velocity_filter(text: str) -> VelocityFilter:
    """``diff``, ``window:N`` (samples) or ``lowpass:HZ`` (cut-off); ValueError names the field.

    A kind without its parameter takes the default parameter (``lowpass`` = ``lowpass:150``).
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError("velocity_filter: need diff, window:N or lowpass:HZ, got "
                         f"{text!r}")
    kind, _, param = text.strip().partition(":")
    if kind not in FILTER_KINDS:
        raise ValueError(f"velocity_filter.kind: must be one of {list(FILTER_KINDS)},"
                         f" got {kind!r}")
    if not param:
        return VelocityFilter(kind=kind)
    if kind == "diff":
        raise ValueError(f"velocity_filter: diff takes no parameter, got {text!r}")
    try:
        if kind == "window":
            return VelocityFilter(kind=kind, window=int(param))
        return VelocityFilter(kind=kind, cutoff_hz=float(param))
    except ValueError as exc:
        if "velocity_filter" in str(exc):
            raise
        raise ValueError(f"velocity_filter: {kind} needs a number after ':', got "
                         f"{param!r}") from None


class VelocityEstimator:
    """Velocities of n channels (rad/s) from angle samples (rad) stamped with plant time (s)."""

    __slots__ = ("cfg", "n", "_hist", "_v", "_last_t", "_kind", "_wc", "_alpha_dt", "_alpha")

    def __init__(self, cfg: VelocityFilter | None = None, n: int = 4):
        self.cfg = cfg or VelocityFilter()
        self.n = n
        self.reset()

    def reset(self) -> None:
        self._hist: deque = deque(maxlen=max(2, self.cfg.window + 1))
        self._v = [0.0] * self.n
        self._last_t: float | None = None
        self._kind = self.cfg.kind
        self._wc = -2.0 * math.pi * self.cfg.cutoff_hz  #: α = 1 − exp(wc Δt)
        # α depends only on Δt, which is the same every cycle at a fixed rate: keep the last
        self._alpha_dt: float | None = None
        self._alpha = 0.0

    @property
    def velocity(self) -> list[float]:
        return list(self._v)

    def update(self, t_s: float, angles) -> list[float] | None:
        last_t = self._last_t
        if last_t is not None and not t_s > last_t:
            return None  # the plant did not advance: a repeated or stale sample
        self._last_t = t_s
        h = self._hist
        angles = tuple(angles)
        h.append((t_s, angles))
        if len(h) < 2:
            return list(self._v)
        kind = self._kind
        if kind == "window":
            t0, a0 = h[0]
        else:
            t0, a0 = h[-2]
        dt = t_s - t0
        if kind == "lowpass":
            if dt != self._alpha_dt:  # here dt is the step since the previous sample
                self._alpha = 1.0 - math.exp(self._wc * dt)
                self._alpha_dt = dt
            alpha = self._alpha
            # v += α (raw − v) with raw = (θ_k − θ_{k−1}) / Δt, in one pass
            v = self._v
            if len(v) == 4 and len(angles) == 4:  # the rig's four brakes, unrolled
                v0, v1, v2, v3 = v
                x0, x1, x2, x3 = angles
                y0, y1, y2, y3 = a0
                self._v = v = [v0 + alpha * ((x0 - y0) / dt - v0),
                               v1 + alpha * ((x1 - y1) / dt - v1),
                               v2 + alpha * ((x2 - y2) / dt - v2),
                               v3 + alpha * ((x3 - y3) / dt - v3)]
            else:
                self._v = v = [vi + alpha * ((a - b) / dt - vi)
                               for vi, a, b in zip(v, angles, a0, strict=True)]
            return list(v)
        raw = [(a - b) / dt for a, b in zip(angles, a0, strict=True)]
        self._v = raw
        return list(raw)
