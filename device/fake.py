"""An in-memory rig for unit tests: scripted sensor frames, every write recorded.

``FakeDevice(frames=...)`` serves frames from a callable ``frame_fn(n_cycle, last_cmd)`` (or a
fixed frame that it re-stamps with a fresh counter and time each read). Faults can be injected
by setting attributes: ``fail_with`` (an exception raised by the next transactions),
``freeze`` (stop advancing the counter), ``faults`` (amplifier fault bits), ``nan`` (NaN
angles), ``extra_current_a`` (current that flows besides the command, e.g. driven by another
master). The measured currents are those of an ideal amplifier: the last command's currents
when ENABLE is set and no fault is latched, else zero, plus ``extra_current_a``.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

from .protocol import BrakeCommand, DeviceDisconnected, SensorFrame

DEFAULT_FRAME = SensorFrame(
    theta_b_rad=(0.0, 0.0, 0.0, 0.0), force_n=(0.0, 0.0), status=1, faults=0, counter=0, t_s=0.0
)


class FakeDevice:
    def __init__(self, frame: SensorFrame = DEFAULT_FRAME, period_s: float = 1e-3,
                 frame_fn: Callable[[int, BrakeCommand | None], SensorFrame] | None = None):
        self.frame = frame
        self.period_s = period_s
        self.frame_fn = frame_fn
        self.writes: list[BrakeCommand] = []
        self.reads = 0
        self.connected = False
        self.fail_with: BaseException | None = None
        self.freeze = False
        self.faults = 0
        self.nan = False
        self.extra_current_a = (0.0, 0.0, 0.0, 0.0)
        self._n = 0
        self._lock = threading.Lock()

    # -- Device protocol
    def connect(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def info(self) -> dict:
        return {"kind": "fake", "transactions_per_cycle": 1}

    def _check(self) -> None:
        if not self.connected:
            raise DeviceDisconnected("fake device: not connected")
        if self.fail_with is not None:
            raise self.fail_with

    def read(self) -> SensorFrame:
        with self._lock:
            self._check()
            self.reads += 1
            if not self.freeze:
                self._n += 1
            last = self.writes[-1] if self.writes else None
            f = self.frame_fn(self._n, last) if self.frame_fn else self.frame
            faults = f.faults | self.faults
            on = last.current_a if last is not None and last.enable and not faults else (
                0.0, 0.0, 0.0, 0.0)
            x = self.extra_current_a
            f = f._replace(counter=self._n, t_s=self._n * self.period_s, faults=faults,
                           heartbeat_echo=last.heartbeat if last else 0,
                           current_a=(on[0] + x[0], on[1] + x[1], on[2] + x[2], on[3] + x[3]))
            if self.nan:
                f = f._replace(theta_b_rad=(math.nan,) * 4)
            return f

    def write(self, cmd: BrakeCommand) -> None:
        with self._lock:
            self._check()
            self.writes.append(cmd)

    def exchange(self, cmd: BrakeCommand) -> SensorFrame:
        self.write(cmd)
        return self.read()
