"""The loop's supervision of the rig: the link, its loss and return, faults and their latch.

A failed transaction releases the brakes through whatever of the link still works, closes the
link and, unless idle, latches the fault; the loop reconnects outside the hot path, every
``reconnect_interval_s``. Every fault releases the brakes at once (zero currents, ENABLE off;
if the link is gone the rig's watchdog does it) and latches FAULTED with its reason
(:meth:`LinkSupervision._latch`, the only way into it). :meth:`LinkSupervision.reset_blocker`
says why a reset would not clear; :meth:`LinkSupervision._healthy` why the rig is not fit to
arm. The per-cycle checks of a reply (freshness, measured currents, fault bits, handle force)
are in the cycle itself (:meth:`brakebench.control.loop.ControlLoop._process`), whose latch
reasons are worded here.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from brakebench.device.protocol import RELEASE, BrakeCommand, DeviceError, DeviceException
from brakebench.device.registers import FaultBits, StatusBits

from brakebench import jit

from ..loopstate import FAST_STATES, LoopRefused, State

if TYPE_CHECKING:
    from brakebench.device.protocol import Device, SensorFrame

    from ..cycle import CycleConfig, CycleResult
    from ..eventlog import EventLog
    from .config import LoopConfig

S = State
_F_WATCHDOG = int(FaultBits.WATCHDOG)
_ST_ESTOP_INPUT = int(StatusBits.ESTOP_INPUT)
_acc = jit.interpreted("brakebench.control.kernels.account")  #: the predicates, written once


class LinkSupervision:
    """The link and fault part of :class:`brakebench.control.loop.ControlLoop`."""

    device: Device
    cfg: LoopConfig
    cycle_cfg: CycleConfig
    state: State
    fault: str | None
    fault_log: EventLog
    last_result: CycleResult | None
    _last_frame: SensorFrame | None

    def _connect(self) -> None:
        try:
            self.device.connect()
            self._link_ok = True
        except Exception as exc:  # noqa: BLE001 - any failure to connect is a latched fault
            self._link_ok = False
            self._latch(f"cannot connect to the rig: {exc}")


    def _reconnect(self, wake: float) -> None:
        """With the link down: try to connect again, every ``reconnect_interval_s``."""
        if wake >= self._next_reconnect:
            self._next_reconnect = wake + self.cfg.reconnect_interval_s
            try:
                self.device.connect()
                self._link_ok = True
            except DeviceException as exc:
                # the rig answered and refused (another master holds it, a wrong key): in
                # every state a fault, with the brakes released as far as the bench can
                self._latch(f"reconnect refused by the rig: {exc}")
            except Exception as exc:  # noqa: BLE001 - keep trying, slowly
                self.fault_log.append((time.time(), self.state.value, f"reconnect: {exc}"))

    def _link_lost(self, reason: str) -> None:
        """A failed transaction (an exception, a timeout, a value that does not decode, on any
        unit). Where the brakes may carry current, zero currents and ENABLE off go out at
        once through whatever of the link still works (:meth:`_release_now`), before anything
        is closed; then the link is closed (reconnect outside the hot path, arming needs
        fresh samples again) and the fault latched. While idle the brakes are already released
        and nothing is commanded, so the loss is only noted."""
        self.io_errors += 1
        self._fresh_cycles = 0
        self.link_error = reason
        why = self._release_now() if self.state in FAST_STATES else None
        try:
            self.device.close()
        except (DeviceError, OSError):
            pass
        self._link_ok = False
        if self.state is S.IDLE:
            self.fault_log.append((time.time(), self.state.value,
                                   f"link lost while idle: {reason}"))
            return
        self._latch(reason)
        if why is not None:
            self.fault_log.append((time.time(), self.state.value,
                                   f"{why}; the rig's watchdog releases the brakes"))

    def _release_now(self) -> str | None:
        """Zero currents and ENABLE off, written now through whatever of the link still works
        (the device's ``release`` where it has one: every amplifier it can reach, a unit that
        refuses or a connection that failed not stopping the others). None: written; else
        why not."""
        self._hb = (self._hb + 1) & 0xFFFF
        cmd = BrakeCommand(RELEASE, self._hb, enable=False)
        release = getattr(self.device, "release", None)
        try:
            if release is not None:
                return release(cmd)
            self.device.write(cmd)
        except Exception as exc:  # noqa: BLE001 - the link may have just died; the fault stands
            return f"release not written: {type(exc).__name__}: {exc}"
        return None

    def _latch(self, reason: str, event: str = "fault") -> None:
        """Release the brakes and latch FAULTED (the only way into it): ``event`` (``fault``
        or ``estop``) through the state table."""
        self._cmd = BrakeCommand(RELEASE, self._cmd.heartbeat, enable=False)
        if self._link_ok:  # release now, not next cycle (the watchdog covers a dead link)
            why = self._release_now()
            if why is not None:
                self.fault_log.append((time.time(), self.state.value, why))
        if self.state is not S.FAULTED:
            self.fault_log.append((time.time(), self.state.value, reason), "fault")
            self.fault = reason
            self.fault_count += 1
        self._go(event)
        run = self.run
        if run is not None and run.stop_status != "faulted":
            if self._link_ok and getattr(self.sink, "error", None) is None:
                # the log goes on for the release cycles, so it shows the brakes let go
                run.stop_status, run.stop_reason = "faulted", reason
                self._release_left = self.cfg.release_cycles
            else:
                self._end_experiment("faulted", reason)
        if self._reset_pending is not None:
            self._reset_pending.finish(error=LoopRefused(f"reset: rig not healthy ({reason})"))
            self._reset_pending = None

    def _healthy(self, require_zero: bool = True) -> str | None:
        """Why the rig is not fit to arm, or None."""
        f = self._last_frame
        if not self._link_ok or f is None:
            return "no link to the rig"
        if self._fresh_cycles < 3:
            return "no fresh sensor data"
        if f.faults:
            return f"rig reports faults 0x{f.faults:x}"
        if self.last_result is not None and not self.last_result.ok:
            return self.last_result.reason
        if require_zero and any(c != 0.0 for c in self._cmd.current_a):
            return "brake commands are not zero"
        return None


    def reset_blocker(self) -> str | None:
        """Why a fault reset would not clear now, in words (None: nothing known against it)."""
        now = time.perf_counter()
        age_ms = (now - self._last_reply_t) * 1e3 if self._last_reply_t else None
        ago = f"last reply {age_ms:.0f} ms ago" if age_ms is not None else "no reply yet"
        if not self._link_ok:
            return f"no link to the rig: {ago}" + (f" ({self.link_error})"
                                                   if self.link_error else "")
        f = self._last_frame
        if f is None:
            return "no sensor data from the rig yet"
        if f.status & _ST_ESTOP_INPUT:
            return "the rig's e-stop input is pressed"
        wd_ms = self.device.info().get("watchdog_timeout_ms")
        gap_ms = max(self._gap_prev, self._gap_cur) * 1e3
        if f.faults & _F_WATCHDOG and wd_ms and gap_ms > wd_ms:
            return (f"rig watchdog still tripping: the largest gap between replies in the last "
                    f"second was {gap_ms:.0f} ms (limit {wd_ms} ms); {ago}")
        if age_ms is not None and wd_ms and age_ms > wd_ms:
            return f"rig watchdog still tripping: {ago} (limit {wd_ms} ms)"
        return None


    def _over_limit(self, m: tuple) -> str | None:
        """The latch reason when a measured current is above the profile's current limit (by
        more than the tolerance) on two cycles in a row, else None."""
        lim = self.cycle_cfg.current_max_a
        j = _acc.current_over(m, lim, self._cur_tol, self._cur_bad) - 1
        if j < 0:
            return None
        return (f"current {m[j]:.2f} A on brake {j + 1} above the profile's limit "
                f"{lim[j]:.3g} A while commanding {self._cmd.current_a[j]:.3g}")

    @staticmethod
    def _command_refused(c: tuple, m: tuple, tau: tuple) -> str:
        """The latch reason for a computed current command that is not finite or not within
        [0, the profile's limit], or whose torque is not finite (the first such brake)."""
        for j in range(4):
            if not math.isfinite(c[j]):
                return f"non-finite current command on brake {j + 1}: {c[j]!r} (refused)"
            if not 0.0 <= c[j] <= m[j]:
                return (f"current command {c[j]:.6g} A on brake {j + 1} outside [0, "
                        f"{m[j]:.6g}] A, the profile's limit (refused)")
            if not math.isfinite(tau[j]):
                return (f"non-finite torque command on brake {j + 1}: {tau[j]!r} "
                        "(refused, not clamped to the current limit)")
        return f"current command {c!r} refused"

    def _current_reason(self, m: tuple, c: tuple) -> str:
        """The latch reason for the brake whose measured current disagrees most."""
        j = _acc.current_worst(m, c)
        return (f"current {m[j]:.2f} A on brake {j + 1} while commanding {c[j]:.3g}"
                f" (for {self._cur_bad} cycles, tolerance {self._cur_tol:g} A)")

