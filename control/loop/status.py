"""What the loop shows other threads: its status, its timing figures, its telemetry.

Read on the request thread while the loop thread runs: copies in one step, percentiles by
partition (:mod:`.timingstats`), never a lock the loop thread waits on.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from ..loopstate import State, wall_to_dict
from ..shapes import shape_doc
from . import timingstats
from .config import ESTOP_LATCH_WAIT_S, STATUS_WINDOW_S

if TYPE_CHECKING:
    from collections import deque

    from brakebench.device.protocol import Device, SensorFrame

    from ..cycle import CycleConfig
    from ..eventlog import EventLog
    from ..loopstate import ExperimentRun, TelemetryCodec
    from .config import LoopConfig
    from .pacing import DeadlineWait
    from .requests import Ticket
    from .timingstats import TimingRings


class LoopStatus:
    """The status part of :class:`brakebench.control.loop.ControlLoop`."""

    device: Device
    cfg: LoopConfig
    cycle_cfg: CycleConfig
    state: State
    fault: str | None
    fault_log: EventLog
    run: ExperimentRun | None
    realtime: dict[str, Any]
    cycles: int
    period_now_s: float
    _stats: TimingRings
    _waiter: DeadlineWait
    _telemetry: deque[bytes]
    _tcodec: TelemetryCodec
    _estop_nowait: Ticket | None
    _last_frame: SensorFrame | None

    def telemetry_since(self, since_seq: int) -> list[dict]:
        """The buffered telemetry frames after ``since_seq``, oldest first."""
        recs = list(self._telemetry)  # one copy under the GIL; the seqs are consecutive
        if not recs:
            return []
        codec = self._tcodec
        n = codec.seq(recs[-1]) - since_seq
        if n <= 0:
            return []
        return [codec.unpack(t) for t in recs[-n:]]  # n >= 1; past the oldest: all of them

    def timing(self, window: int | None = None) -> dict[str, Any]:
        """Lateness/period/compute/I-O percentiles (µs) over the last ``window`` cycles."""
        out: dict[str, Any] = {"cycles": self.cycles, "overruns": self.overruns,
                               "missed_cycles": self.missed, "io_errors": self.io_errors,
                               "link_down_cycles": self.link_down_cycles,
                               "fault_count": self.fault_count}
        elapsed = (time.perf_counter() - self._t_start) if self._t_start else 0.0
        out["achieved_hz"] = self.cycles / elapsed if elapsed > 0 else 0.0
        out.update(self._stats.window(self.cycles, window))
        return out

    def health(self, t: dict) -> tuple[str, list[str]]:
        """``ok`` | ``degraded`` | ``failing`` for the loop figures of :meth:`timing`, with the
        reasons: so that no healthy figure is shown beside a failing one."""
        return timingstats.health(t, self.period_now_s, self._link_ok)

    @property
    def fresh_cycles(self) -> int:
        """Consecutive cycles with a new, healthy sample (arming needs 3)."""
        return self._fresh_cycles

    def status(self) -> dict[str, Any]:
        # a status read after an e-stop shows it: wait (briefly) for the loop to latch it
        r = self._estop_nowait
        if r is not None and not r.done.is_set() and self.alive:
            r.done.wait(ESTOP_LATCH_WAIT_S)
        # the last STATUS_WINDOW_S at the rate the loop runs now (idle or full)
        t = self.timing(window=max(2, int(STATUS_WINDOW_S / self.period_now_s)))
        f = self._last_frame
        run = self.run
        exp = None
        if run is not None:
            dur = run.experiment.duration_s
            exp = {"id": run.experiment_id, "t_s": run.t_s,
                   "progress": min(1.0, run.t_s / dur) if dur > 0 else 0.0}
        rt = {k: v for k, v in self.realtime.items() if not k.startswith("_")}
        health, reasons = self.health(t)
        return {
            "state": self.state.value,
            "fault": self.fault,
            "rig": {"link_ok": self._link_ok, "last_link_error": self.link_error,
                    **self.device.info(),
                    "status_bits": f.status if f else None, "fault_bits": f.faults if f else None,
                    "sample_counter": f.counter if f else None, "t_s": f.t_s if f else None},
            "loop": {"achieved_hz": t.get("achieved_hz_window", t["achieved_hz"]),
                     "lateness_us": {k: t["lateness_us"][k] for k in ("p50", "p99", "p999")},
                     "overruns": self.overruns, "cycles": self.cycles,
                     "missed_cycles": self.missed, "rate_hz": self.cfg.rate_hz,
                     "rate_hz_now": 1.0 / self.period_now_s,
                     "idle_rate_hz": self.cfg.idle_rate_hz,
                     "missed_in_window": t["missed_in_window"],
                     "spin_us": self._waiter.spin_s * 1e6,
                     "health": health, "health_reasons": reasons,
                     "mode": self.cfg.mode, "controller": self.cycle_cfg.controller,
                     "cycle_engine": self.cycle_engine},
            "reset_blocker": self.reset_blocker() if self.state is State.FAULTED else None,
            "experiment": exp,
            "walls": [wall_to_dict(w) for w in self.walls],
            "shapes": [shape_doc(s) for s in self.shapes],
            "realtime": rt,
            "faults": self.fault_log.recent(10),  # the kept faults and the last ten events
        }

