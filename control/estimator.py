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

from brakebench import jit

_est = jit.interpreted("brakebench.control.kernels.estimator")
_estimate = _est.estimate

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
    """Velocities of n channels (rad/s) from angle samples (rad) stamped with plant time (s).

    ``diff`` and ``lowpass`` run the kernel :func:`brakebench.control.kernels.estimator.
    estimate` (four channels at a time: fewer are padded, more are split), ``window`` keeps
    its history here."""

    __slots__ = ("cfg", "n", "_hist", "_v", "_last_t", "_X")

    def __init__(self, cfg: VelocityFilter | None = None, n: int = 4):
        self.cfg = cfg or VelocityFilter()
        self.n = n
        self.reset()

    def reset(self) -> None:
        self._hist: deque = deque(maxlen=max(2, self.cfg.window + 1))
        self._v = [0.0] * self.n
        self._last_t: float | None = None
        kind = self.cfg.kind
        #: the kernel's state per four channels (None: ``window``)
        self._X = None if kind == "window" else [
            _est.start(kind == "lowpass", self.cfg.cutoff_hz) for _ in range(0, self.n, 4)]

    @property
    def velocity(self) -> list[float]:
        return list(self._v)

    def update(self, t_s: float, angles) -> list[float] | None:
        X = self._X
        if X is not None:
            if self.n == 4:
                x, ok = _estimate(X[0], t_s, angles)
                if not ok:
                    return None  # the plant did not advance: a repeated or stale sample
                X[0] = x
                self._v = v = [x[8], x[9], x[10], x[11]]
                return list(v)
            return self._update_chunks(t_s, tuple(angles))
        last_t = self._last_t
        if last_t is not None and not t_s > last_t:
            return None  # the plant did not advance: a repeated or stale sample
        self._last_t = t_s
        h = self._hist
        angles = tuple(angles)
        h.append((t_s, angles))
        if len(h) < 2:
            return list(self._v)
        t0, a0 = h[0]  # ``window``: over the samples kept
        dt = t_s - t0
        raw = [(a - b) / dt for a, b in zip(angles, a0, strict=True)]
        self._v = raw
        return list(raw)

    def _update_chunks(self, t_s: float, angles: tuple) -> list[float] | None:
        """``update`` of n ≠ 4 channels, four at a time (the last four padded with zeros)."""
        if len(angles) != self.n:
            raise ValueError(f"need {self.n} angles, got {len(angles)}")
        X = self._X
        v: list[float] = []
        for j in range(len(X)):
            chunk = (angles[4 * j:4 * j + 4] + (0.0, 0.0, 0.0))[:4]
            x, ok = _estimate(X[j], t_s, chunk)
            if not ok:
                return None
            X[j] = x
            v.extend(x[8:12])
        self._v = v = v[:self.n]
        return list(v)
