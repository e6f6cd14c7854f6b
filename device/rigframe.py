"""The cycle's :class:`~brakebench.device.protocol.SensorFrame` of a multi-device rig: its
roles' values (signal name -> engineering value) made into the frame the loop reads, with
substitutes for the brakebench-only registers a rig lacks (``layout.substitutes``).

* Encoder counts are unwrapped (at their type's width) into angles with the profile's counts
  per revolution, signs and offsets; force times the profile's ``force_scale``.
* Status and faults come from the ``status``/``faults`` words, or are composed from per-brake
  status words (any brake's fault bit: ``StatusBits.FAULT`` and ``FaultBits.AMPLIFIER``).
* Without ``plant_time_us``: host time, or (``cycle_period_s`` given, a lockstep plant's) the
  good exchanges times that period (``cycle_time``); without ``sample_counter``: a
  read-success counter; without measured currents, the commanded ones
  (``commanded_current``); ``heartbeat_echo`` is checked where the rig has it
  (:class:`EchoMismatch`).
"""

from __future__ import annotations

import math
import time

from .protocol import RELEASE, BrakeCommand, DeviceError, SensorFrame
from .signals import BRAKES, DType, FaultBits, StatusBits

TWO_PI = 2.0 * math.pi
_BIT_WIDTH = {DType.INT16: 16, DType.UINT16: 16, DType.INT32: 32, DType.UINT32: 32}


class EchoMismatch(DeviceError):
    """The rig echoes another heartbeat than the bench wrote (the caller releases, then
    raises it)."""


class RigFrames:
    """SensorFrames of a :class:`~brakebench.device.layout.RigLayout`'s role values."""

    def __init__(self, layout, profile, cycle_period_s: float | None = None):
        self.layout, self.profile, self.cycle_period_s = layout, profile, cycle_period_s
        self.regmap = m = layout.regmap
        names = {s.name for s in m}
        self._enc = tuple(f"encoder{i}_counts" for i in BRAKES)
        self._enc_mod = tuple((1 << _BIT_WIDTH[m[n].dtype]) * m[n].scale
                              if m[n].dtype in _BIT_WIDTH else None for n in self._enc)
        self._cur_meas = tuple(f"brake{i}_current_a" for i in BRAKES)
        #: the rig measures the currents (else the frame carries the commanded ones)
        self.measured = all(n in names for n in self._cur_meas)
        self._brake_status = tuple(n for n in (f"brake{i}_status" for i in BRAKES) if n in names)
        self._status_bits = {n: layout.bits(n) for n in self._brake_status}
        self._heartbeat = "heartbeat" in names
        self._echo = "heartbeat_echo" in names
        self._counter_sig = "sample_counter" in names
        self._time_sig = "plant_time_us" in names
        self._scale = TWO_PI / profile.encoder_counts_per_rev
        self._reads_ok = 0
        #: heartbeat echoes that were not the heartbeat written
        self.echo_errors = 0
        self.reset()

    def substitutes(self) -> list[str]:
        """The substitutes in use (for ``info()``)."""
        subs = list(self.layout.substitutes)
        if self.cycle_period_s is not None and "host_time" in subs:
            subs[subs.index("host_time")] = "cycle_time"
        if not self.measured:
            subs.append("commanded_current")
        return subs

    def reset(self) -> None:
        """Forget the previous frame (a new connection)."""
        self._enc_raw: list | None = None
        self._enc_acc = [0.0, 0.0, 0.0, 0.0]
        self._time_raw: int | None = None
        self._time_us = 0
        self._t0 = time.monotonic()

    def frame(self, v: dict, cmd: BrakeCommand | None, last_hb: int | None) -> SensorFrame:
        """The frame of the role values ``v`` read with ``cmd`` (None: a read alone), the
        heartbeat written last being ``last_hb``."""
        p = self.profile
        # heartbeat echo: the heartbeat just written (or the one before, where the echo
        # lives on another device than the heartbeat and was read while it was written)
        echo = int(v["heartbeat_echo"]) if self._echo else (last_hb or 0)
        if self._echo and cmd is not None and self._heartbeat:
            hb = last_hb
            if echo != hb and echo != ((hb - 1) & 0xFFFF):
                self.echo_errors += 1
                s = self.regmap["heartbeat_echo"]
                d = self.layout.device(s.device)
                raise EchoMismatch(f"{d.name} (modbus://{d.host}:{d.port} unit {d.unit}) "
                                  f"{s.table.value} @{s.address}: heartbeat_echo {echo}, "
                                  f"the bench wrote {hb}")
        raw = [v[n] for n in self._enc]
        if self._enc_raw is None:
            self._enc_acc = [float(x) for x in raw]
        else:
            acc, prev = self._enc_acc, self._enc_raw
            for i in range(4):
                mod = self._enc_mod[i]
                d = raw[i] - prev[i]
                if mod is not None:  # wrap-safe difference at the counter's width
                    d = (d + mod / 2) % mod - mod / 2
                acc[i] += d
        self._enc_raw = raw
        sc, sg, off = self._scale, p.encoder_sign, p.encoder_offset_rad
        acc = self._enc_acc
        theta = tuple(sg[i] * acc[i] * sc + off[i] for i in range(4))
        fs = p.force_scale
        force = (float(v["force_x_n"]) * fs[0], float(v["force_y_n"]) * fs[1])
        if self.measured:
            current = tuple(float(v[n]) for n in self._cur_meas)
        elif cmd is not None:
            m = p.current_max_a
            current = tuple(min(max(float(x), 0.0), m[i]) if x == x else 0.0
                            for i, x in enumerate(cmd.current_a))
        else:
            current = RELEASE
        if self._brake_status:
            faulted = enabled_all = False
            enabled_all = True
            for n in self._brake_status:
                b, w = self._status_bits[n], int(v[n])
                if w & b.get("fault", 0):
                    faulted = True
                if "enabled" in b and not w & b["enabled"]:
                    enabled_all = False
            if not any("enabled" in self._status_bits[n] for n in self._brake_status):
                enabled_all = cmd is not None and cmd.enable
            status = (int(StatusBits.ENABLED) if enabled_all and not faulted else 0) | (
                int(StatusBits.FAULT) if faulted else 0)
            faults = int(FaultBits.AMPLIFIER) if faulted else 0
        else:
            status = int(v.get("status", 0))
            faults = int(v.get("faults", 0))
        self._reads_ok += 1
        counter = int(v["sample_counter"]) if self._counter_sig else self._reads_ok & 0xFFFFFFFF
        if self._time_sig:
            tr = int(v["plant_time_us"])
            if self._time_raw is None:
                self._time_us = tr
            else:
                self._time_us += (tr - self._time_raw) & 0xFFFFFFFF
            self._time_raw = tr
            t_s = self._time_us * 1e-6
        elif self.cycle_period_s is not None:
            t_s = self._reads_ok * self.cycle_period_s
        else:
            t_s = time.monotonic() - self._t0
        return SensorFrame(theta, force, status, faults, counter, t_s, echo, current)
