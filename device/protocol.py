"""The rig as the control loop sees it: one small interface, no Modbus in sight.

Implementations: :class:`brakebench.device.modbus.ModbusDevice` (pymodbus over TCP, one FC23 per
cycle on a contiguous process image) and :class:`brakebench.device.fake.FakeDevice` (in memory,
records every write). The loop, its tests and the bench process use only :class:`Device`.

Units: brake-shaft angles in radians (multi-turn, unwrapped from the int32 encoder counts and
converted with the profile's resolution and signs), handle force in newtons (the force the hand
applies to the handle), currents in amperes (magnitudes: a brake cannot choose its direction),
plant time in seconds (unwrapped from the rig's µs counter).

Errors are :class:`DeviceError` subclasses (``OSError``, so the CLI reports them in one line);
each names the unit and address involved where there is one.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable


class DeviceError(OSError):
    """A transaction with the rig failed."""

    kind = "device"


class DeviceTimeout(DeviceError):
    """No reply within the profile's timeout (a sensor timeout)."""

    kind = "timeout"


class DeviceDisconnected(DeviceError):
    """The connection is gone (refused, reset, closed by the peer)."""

    kind = "disconnected"


class DeviceException(DeviceError):
    """The rig answered with a Modbus exception (bad address or value)."""

    kind = "exception"


class SensorFrame(NamedTuple):
    """One sample of the rig's inputs, in engineering units.

    A NamedTuple (immutable, like a frozen dataclass) because the loop makes one per cycle:
    0.7 µs made positionally against 3.2 µs for the frozen dataclass with keywords (warm)."""

    theta_b_rad: tuple[float, float, float, float]  #: brake-shaft angles θB1..θB4
    force_n: tuple[float, float]  #: handle force (Fx, Fy) applied by the hand
    status: int  #: amplifier status bits (device.registers.StatusBits)
    faults: int  #: latched amplifier faults (device.registers.FaultBits); 0 = healthy
    counter: int  #: sample counter (raw, wraps mod 2**32); unchanged ⇒ stale sample
    t_s: float  #: plant time [s], unwrapped
    heartbeat_echo: int = 0  #: heartbeat of the last command the rig applied
    current_a: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  #: measured currents


class BrakeCommand(NamedTuple):
    """One command: four current magnitudes [A] and the heartbeat that makes it valid.

    A NamedTuple (immutable, like a frozen dataclass) because the loop makes two per cycle, and
    a frozen dataclass takes about twice as long to make (2.3 against 1.3 µs, warm)."""

    current_a: tuple[float, float, float, float]
    heartbeat: int
    enable: bool = True
    fault_reset: bool = False


RELEASE = (0.0, 0.0, 0.0, 0.0)


@runtime_checkable
class Device(Protocol):
    def connect(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> SensorFrame: ...

    def write(self, cmd: BrakeCommand) -> None: ...

    def exchange(self, cmd: BrakeCommand) -> SensorFrame:
        """Write ``cmd`` then read the inputs, in one transaction where the map allows."""
        ...

    def info(self) -> dict: ...
