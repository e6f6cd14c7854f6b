"""The loop's timing statistics: ring buffers of the last cycles' figures, and their percentiles.

The loop thread writes one slot per cycle straight into the rings (``per``, ``cmp``, ``io``,
indexed by cycle; ``dlat`` by deadline, skipped deadlines included); any thread reads the
percentiles (:meth:`TimingRings.window`). All figures in microseconds.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_NONE = {"p50": None, "p99": None, "p999": None, "max": None}


def quantiles(a: np.ndarray) -> tuple[float, float, float]:
    """p50, p99, p99.9 (nearest rank below) by one ``np.partition``.

    Called on the request thread while the loop thread runs: ``np.percentile`` costs
    ~130 µs of fixed overhead per call plus the sort and holds the GIL throughout (a 10 000
    sample window, four arrays: ~1.5 ms per status, measured gaps of up to 4 ms in a
    competing thread); a partition of a 2 000 sample window takes ~20 µs.
    """
    n = a.size
    ks = [int(q * (n - 1)) for q in (0.5, 0.99, 0.999)]
    p = np.partition(a, ks)
    return float(p[ks[0]]), float(p[ks[1]]), float(p[ks[2]])


class TimingRings:
    """The last ``n`` cycles' period, compute and I/O times, and the lateness of every deadline.

    ``per[i]``, ``cmp[i]``, ``io[i]``: cycle ``i % n`` (NaN: no transaction that cycle);
    ``dlat``: the lateness per deadline, a skipped one stored negative (at least one period
    late); ``dlmark[i]``: the deadlines recorded before cycle ``i``; ``ndl``: all deadlines so
    far. The loop thread writes the slots itself (one cycle, no call); :meth:`skip` records
    skipped deadlines."""

    __slots__ = ("n", "per", "cmp", "io", "dlat", "dlmark", "ndl")

    def __init__(self, n: int):
        self.n = n
        self.per = np.zeros(n)
        self.cmp = np.zeros(n)
        self.io = np.zeros(n)
        self.dlat = np.zeros(n)
        self.dlmark = np.zeros(n, dtype=np.int64)
        self.ndl = 0

    def skip(self, skipped: int, period: float) -> None:
        """Record skipped deadlines: the j-th of k is (k - j) periods late (stored negative)."""
        W = self.n
        k = min(skipped, W)
        vals = -period * 1e6 * np.arange(k, 0, -1, dtype=float)
        j = self.ndl % W
        first = min(k, W - j)
        self.dlat[j:j + first] = vals[:first]
        self.dlat[:k - first] = vals[first:]
        self.ndl += k

    def window(self, cycles: int, window: int | None = None) -> dict[str, Any]:
        """The percentiles (µs) of the last ``window`` of ``cycles`` cycles (all kept: None):
        ``lateness_us`` over their deadlines, ``period_us``, ``compute_us``, ``roundtrip_us``,
        ``missed_in_window`` of ``deadlines_in_window``, and ``achieved_hz_window`` (fewer than
        two cycles: no figures, no ``achieved_hz_window``)."""
        W = self.n
        n = min(cycles, W)
        if window is not None:
            n = min(n, window)
        out: dict[str, Any] = {"missed_in_window": 0, "deadlines_in_window": 0}
        if n < 2:
            for k in ("lateness_us", "period_us", "compute_us", "roundtrip_us"):
                out[k] = dict(_NONE)
            return out
        idx = (cycles - n + np.arange(n)) % W
        nd = min(W, self.ndl - int(self.dlmark[(cycles - n) % W]))
        didx = (self.ndl - nd + np.arange(nd)) % W
        missed_w = int(np.count_nonzero(self.dlat[didx] < 0)) if nd else 0
        out["missed_in_window"] = missed_w
        out["deadlines_in_window"] = nd
        for k, arr, ix in (("lateness_us", self.dlat, didx), ("period_us", self.per, idx),
                           ("compute_us", self.cmp, idx), ("roundtrip_us", self.io, idx)):
            a = np.abs(arr[ix]) if k == "lateness_us" else arr[ix]
            a = a[np.isfinite(a)]
            if a.size == 0:
                out[k] = dict(_NONE)
                continue
            q = quantiles(a)
            out[k] = {"p50": q[0], "p99": q[1], "p999": q[2], "max": float(a.max())}
        per = self.per[idx][1:]
        out["achieved_hz_window"] = 1e6 / float(per.mean()) if per.size and per.mean() > 0 else 0.0
        return out


def health(t: dict, period_s: float, link_ok: bool) -> tuple[str, list[str]]:
    """``ok`` | ``degraded`` | ``failing`` for the loop figures ``t`` (of
    :meth:`ControlLoop.timing`) at the period in force, with the reasons: so that no healthy
    figure is shown beside a failing one."""
    reasons_fail, reasons_deg = [], []
    period_us = period_s * 1e6
    nd = t.get("deadlines_in_window") or 0
    if nd:
        pct = 100.0 * t["missed_in_window"] / nd
        if pct > 0.5:
            reasons_fail.append(f"{pct:.1f} % of deadlines skipped")
        elif t["missed_in_window"]:
            reasons_deg.append(f"{t['missed_in_window']} deadlines skipped")
    p99 = t["lateness_us"]["p99"]
    if p99 is not None:
        if p99 > period_us:
            reasons_fail.append(f"lateness p99 {p99:.0f} µs > one period")
        elif p99 > 0.25 * period_us:
            reasons_deg.append(f"lateness p99 {p99:.0f} µs")
    if not link_ok:
        reasons_fail.append("no link to the rig")
    if reasons_fail:
        return "failing", reasons_fail + reasons_deg
    return ("degraded" if reasons_deg else "ok"), reasons_deg
