"""What an emulator process says of itself once it listens (:class:`EmulatorReady`).

Started with ``--ready-json`` (as the bench process starts it), the emulator prints one line
first on its stdout, :meth:`EmulatorReady.to_line`: a fixed prefix and a JSON object. Its
parent reads it back with :meth:`EmulatorReady.from_line`, which refuses (``ValueError``,
naming the field) anything else; no regex on a human banner. Without the flag the emulator
prints its human ``listening on`` banner, for people.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

from brakebench.control.model.enums import (
    EMULATOR_MODES,
    FIDELITY_LEVELS,
    PRIORITIES,
    RESOLVED_ENGINES,
)

#: the start of the line :meth:`EmulatorReady.to_line` prints
PREFIX = "brakebench-ready "
#: the event loops a server runs (``auto`` resolved: :mod:`brakebench.emulator.eventloop`)
EVENT_LOOPS = ("uvloop", "asyncio")


def _text(name: str, val, allowed: tuple[str, ...] | None = None) -> None:
    if not isinstance(val, str) or not val:
        raise ValueError(f"{name}: must be a non-empty string, got {val!r}")
    if allowed is not None and val not in allowed:
        raise ValueError(f"{name}: must be one of {list(allowed)}, got {val!r}")


def _port(name: str, val) -> None:
    if type(val) is not int or not 1 <= val <= 65535:
        raise ValueError(f"{name}: must be an integer in [1, 65535], got {val!r}")


@dataclass(frozen=True)
class EmulatorReady:
    """Where the emulator listens and what it runs (``plant_engine``: as resolved, never
    ``auto``); serving a profile, ``profile`` names it and ``devices`` maps each device's name
    to the (host, port) it bound."""

    host: str
    port: int
    mode: str
    fidelity: str
    plant_engine: str
    event_loop: str
    design: str
    priority: str
    refused: str | None = None  #: why the asked-for priority was not had, else None
    profile: str | None = None
    devices: dict[str, tuple[str, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _text("host", self.host)
        _port("port", self.port)
        _text("mode", self.mode, EMULATOR_MODES)
        _text("fidelity", self.fidelity, FIDELITY_LEVELS)
        _text("plant_engine", self.plant_engine, RESOLVED_ENGINES)
        _text("event_loop", self.event_loop, EVENT_LOOPS)
        _text("design", self.design)
        _text("priority", self.priority, PRIORITIES)
        if self.refused is not None:
            _text("refused", self.refused)
        if self.profile is not None:
            _text("profile", self.profile)
        if not isinstance(self.devices, dict):
            raise ValueError(f"devices: must be an object, got {self.devices!r}")
        devices = {}
        for name, addr in self.devices.items():
            _text("devices", name)
            if not isinstance(addr, list | tuple) or len(addr) != 2:
                raise ValueError(f"devices.{name}: must be [host, port], got {addr!r}")
            _text(f"devices.{name} host", addr[0])
            _port(f"devices.{name} port", addr[1])
            devices[name] = (addr[0], addr[1])
        if devices and self.profile is None:
            raise ValueError("devices: only with a profile")
        object.__setattr__(self, "devices", devices)

    def to_line(self) -> str:
        """One line (no newline): :data:`PREFIX` and the fields as a JSON object."""
        return PREFIX + json.dumps(asdict(self), separators=(",", ":"), sort_keys=True)

    @classmethod
    def from_line(cls, line: str) -> EmulatorReady:
        """The :class:`EmulatorReady` of a line :meth:`to_line` made; ``ValueError`` naming
        what is wrong with any other (no prefix, not JSON, a field missing, unknown or out of
        its range)."""
        text = line.strip()
        if not text.startswith(PREFIX):
            raise ValueError(f"not a ready line (no {PREFIX!r} prefix): {text[:80]!r}")
        try:
            doc = json.loads(text[len(PREFIX):])
        except json.JSONDecodeError as exc:
            raise ValueError(f"ready line: not JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise ValueError(f"ready line: must be a JSON object, got {type(doc).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(doc) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown field of the ready line")
        required = [f.name for f in fields(cls) if f.name not in
                    ("refused", "profile", "devices")]
        missing = [n for n in required if n not in doc]
        if missing:
            raise ValueError(f"{missing[0]}: missing from the ready line")
        return cls(**doc)

    def banner(self) -> str:
        """In words, as the emulator's human banner says it."""
        served = (f"profile {self.profile}, {len(self.devices)} devices, "
                  if self.profile is not None else "")
        return (f"brakebench emulator: listening on {self.host}:{self.port} (mode {self.mode}, "
                f"{served}fidelity {self.fidelity}, plant engine {self.plant_engine}, "
                f"event loop {self.event_loop}, design {self.design}, "
                f"priority {self.priority}"
                + (f", refused: {self.refused}" if self.refused else "") + ")")
