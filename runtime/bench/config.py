"""What the bench process is started with: :class:`BenchConfig`, one JSON line on its stdin.

:meth:`brakebench.runtime.client.BenchClient.spawn` checks the values and builds it; the bench
process reads it back with :meth:`BenchConfig.from_json`, which refuses a key it does not know.
:class:`TestHooks` are for tests only: they stand in for a slow, loaded host.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any

#: the rigs besides ``modbus://HOST:PORT``
RIG_KINDS = ("emulator", "fake", "profile")


def validate_rig(rig: str) -> None:
    if rig in RIG_KINDS:
        return
    from brakebench.device.modbus import parse_rig_url

    parse_rig_url(rig)  # ValueError naming "rig"


def layout_of(profile):
    """The profile's rig layout (its ``devices``), or None for the built-in maps."""
    layout = getattr(profile, "layout", None)
    return layout() if layout is not None else None


def check_profile_rig(rig: str, has_devices: bool, profile_name: str) -> None:
    """A profile with ``devices`` runs with ``--rig profile`` (the devices' own addresses) or
    ``--rig emulator`` (the emulator serves those devices on free ports); ``--rig profile``
    needs such a profile. Anything else is refused in one line."""
    if rig == "profile" and not has_devices:
        raise ValueError(f"rig: profile needs a profile with devices; {profile_name!r} has "
                         "none (use --rig emulator or modbus://HOST:PORT)")
    if has_devices and rig not in ("profile", "emulator"):
        raise ValueError(f"rig: profile {profile_name!r} names its devices' addresses: use "
                         f"--rig profile (or emulator), not {rig!r}")


@dataclass(frozen=True)
class TestHooks:
    """For tests only (all off by default): stand-ins for a slow, loaded host."""

    __test__ = False  # not a pytest test class

    #: the bench process waits this long before it reports its address (a slow start)
    start_delay_s: float = 0.0
    #: the loop's first connect to the rig takes this much longer (a slow first link)
    link_delay_s: float = 0.0
    #: how long a start waits for the loop to take it (None: 5 s); past it, not applied
    start_request_timeout_s: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                                  or not v >= 0.0):
                raise ValueError(f"test_hooks.{f.name}: must be a number >= 0, got {v!r}")


@dataclass(frozen=True)
class BenchConfig:
    """The bench process's configuration (:meth:`BenchClient.spawn` documents each field)."""

    data_dir: str
    authkey: str  #: hex: the key both channels authenticate with
    rig: str = "emulator"
    design: str | dict = "after"
    profile: str | dict | None = None
    emulator_mode: str = "realtime"
    rate_hz: float = 1000.0
    controller: str = "coercive"
    realtime: bool = True
    emulator_options: dict = field(default_factory=dict)
    emulator_priority: str = "normal"
    scene: dict | None = None
    keep_awake: bool = False
    velocity_filter: str | None = None
    idle_rate_hz: float | None = None
    cycle_engine: str = "auto"
    spin_quantile: float | None = None
    #: the CPUs of the process that started the bench, before it kept off (rtcpu)
    cpus: list[int] | None = None
    #: document keys a caller set itself, recorded with that source (run_numerics)
    knob_sources: dict = field(default_factory=dict)
    #: the start's wait for the link and fresh samples (None: 10 s)
    ready_timeout_s: float | None = None
    test_hooks: TestHooks = field(default_factory=TestHooks)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BenchConfig:
        """From :meth:`to_json`'s form; a ``TypeError`` names a key it does not know or a
        required one missing."""
        d = dict(d)
        hooks = d.pop("test_hooks", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TypeError(f"bench configuration: unknown key {unknown[0]!r}")
        return cls(**d, test_hooks=TestHooks(**(hooks or {})))

    @classmethod
    def from_json(cls, line: str) -> BenchConfig:
        return cls.from_dict(json.loads(line))

    def public(self) -> dict[str, Any]:
        """The configuration as a dict without the key (:attr:`BenchClient.info`)."""
        info = asdict(self)
        info["authkey"] = None
        return info
