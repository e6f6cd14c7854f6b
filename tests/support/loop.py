"""Helpers shared by the loop tests: polling for a condition, and the real loop on a real
Modbus client against an emulator (lockstep, no real-time scheduling)."""

from __future__ import annotations

import time

from brakebench.control.cycle import CycleConfig
from brakebench.control.design import Design
from brakebench.control.loop import ControlLoop, LoopConfig
from brakebench.control.passive import ControlParams
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile


def wait_until(pred, timeout_s: float = 5.0, every_s: float = 0.005) -> bool:
    """Poll ``pred`` until it is true (True) or ``timeout_s`` has passed (False)."""
    t = time.monotonic() + timeout_s
    while time.monotonic() < t:
        if pred():
            return True
        time.sleep(every_s)
    return False


def modbus_loop(port: int, design: Design, controller: str = "coercive",
                timeout_s: float = 0.5, sink=None) -> ControlLoop:
    """A started lockstep ``ControlLoop`` on ``ModbusDevice`` at 127.0.0.1:``port``, with the
    design's default profile, once it has fresh samples."""
    prof = load_profile(None, design.limits)
    dev = ModbusDevice("127.0.0.1", port, prof, timeout_s=timeout_s)
    cyc = CycleConfig(design, controller, ControlParams(tau_max_nm=prof.effective_torque_max_nm),
                      prof.torque_constant_nm_per_a, prof.current_max_a)
    loop = ControlLoop(dev, cyc, LoopConfig(mode="lockstep", realtime=False,
                                            reconnect_interval_s=0.05), sink=sink)
    loop.start()
    if not wait_until(lambda: loop._fresh_cycles > 5, 30.0):  # noqa: SLF001
        loop.stop()
        raise AssertionError(f"no fresh samples from the emulator: {loop.fault}")
    return loop
