"""A rig described device by device: the devices of a profile, their signals, and the cycle's
transfers (the plan) each device gets.

API note (against the shared spec): as named there, plus ``ProfileError`` defined here (and
re-exported by :mod:`~brakebench.device.profile`, the same class), :func:`build_layout`,
``RigLayout.plan(device)``, ``RigLayout.bits(name)``, ``RigLayout.single_transfer(name, write)``,
``DevicePlan.requests``, ``Transfer.is_write``; an FC23 request is the pair of transfers
described below. ``DeviceSpec`` fields have defaults (host 127.0.0.1, unit 1, ...).

The model the multi-device client and the profile-serving emulator share. A profile with
``devices`` and ``signals`` (see ``docs/profile.md``) becomes a :class:`RigLayout`:

* :class:`DeviceSpec` - one Modbus device (host, port, unit, timeout, the function codes it
  answers, its own watchdog if any);
* its signals are :class:`~brakebench.device.signals.Signal` s of one
  :class:`~brakebench.device.regmap.RegisterMap` (``device`` set to the device's name, ``unit_id``
  to its unit), ``block`` "command" for what the loop writes each cycle, "input" for what it
  reads, "config"/"session" for what is written or read at connect only;
* :meth:`RigLayout.plans` - per device, the cycle's :class:`Transfer` s: the fewest per table,
  merging reads whose gap is at most :data:`MAX_GAP_WORDS`, never past 125 read / 123 write
  registers (2000 / 1968 bits), writes by FC16 (FC6 per word where the device lacks 16), FC23
  where the device lists it (then the first holding write and the first holding read are one
  FC23 request: both appear with ``function`` 23, the write in ``writes`` and the read in
  ``reads``). A write never covers a register it does not own.
* :meth:`RigLayout.encode_transfer` / :meth:`RigLayout.decode_transfer` - the words of one
  transfer (bits, one 0/1 per bit, for coils and discrete inputs).

What each signal name (role) means is :mod:`~brakebench.device.roles`.

:func:`build_layout` validates a layout and refuses a bad one with one :class:`ProfileError`
line naming the field (``signals.NAME.FIELD`` or ``devices.NAME.FIELD``) and the reason.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from .codec import _decode, _encode, _make_codec
from .regmap import RegisterMap
from .roles import (  # noqa: F401 - the roles: re-exported
    _INT_ROLES,
    _INT_TYPES,
    BIT_ROLES,
    CONFIG_ROLES,
    NATIVE_BITS,
    READ_ROLES,
    REQUIRED_ROLES,
    SUBSTITUTES,
    WRITE_ROLES,
    role_access,
    role_unit,
)
from .signals import (
    BRAKES,
    Access,
    DType,
    RegisterMapError,
    Signal,
    Table,
)

#: Reads merge signals whose gap (unused registers between them) is at most this.
MAX_GAP_WORDS = 8
#: Modbus limits per request (registers; bits for coils and discrete inputs).
READ_MAX = {Table.HOLDING: 125, Table.INPUT: 125, Table.COIL: 2000, Table.DISCRETE: 2000}
WRITE_MAX = {Table.HOLDING: 123, Table.COIL: 1968}
FC23_WRITE_MAX = 121
FC23_READ_MAX = 125
#: The function codes a device may list, and the default.
FUNCTIONS = frozenset({1, 2, 3, 4, 5, 6, 15, 16, 23})
DEFAULT_FUNCTIONS = frozenset({3, 4, 6, 16})
READ_FC = {Table.COIL: 1, Table.DISCRETE: 2, Table.HOLDING: 3, Table.INPUT: 4}


class ProfileError(ValueError):
    """A device profile is invalid; the message starts with the field name."""


# ---- the model --------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeviceSpec:
    """One Modbus device of a rig."""

    name: str
    host: str = "127.0.0.1"
    port: int = 502
    unit: int = 1
    timeout_s: float = 0.01
    functions: frozenset[int] = DEFAULT_FUNCTIONS
    #: the device's own watchdog [ms], or None (no watchdog)
    watchdog_timeout_ms: int | None = None
    #: the signal the host writes watchdog_timeout_ms to at connect (None: the device's is fixed)
    watchdog_signal: str | None = None


@dataclass(frozen=True)
class Transfer:
    """One Modbus request of the cycle: ``count`` registers (bits for coils/discrete inputs)
    of ``table`` from ``address`` on ``device``, by function ``function``; ``signals`` are the
    names inside, by address."""

    device: str
    table: Table
    function: int
    address: int
    count: int
    signals: tuple[str, ...]

    @property
    def is_write(self) -> bool:
        return self.function in (5, 6, 15, 16)


@dataclass(frozen=True)
class DevicePlan:
    """A device's transfers of one cycle: ``writes`` first, then ``reads``. An FC23 pair is the
    first write and the first read, both with ``function`` 23 (one request)."""

    device: DeviceSpec
    writes: tuple[Transfer, ...]
    reads: tuple[Transfer, ...]

    @property
    def requests(self) -> int:
        """Modbus requests per cycle (an FC23 pair is one)."""
        fc23 = 1 if self.writes and self.writes[0].function == 23 else 0
        return len(self.writes) + len(self.reads) - fc23


@dataclass(frozen=True)
class RigLayout:
    """A rig's devices, its register map (all devices' signals) and the substitutes it uses."""

    name: str
    devices: tuple[DeviceSpec, ...]
    regmap: RegisterMap
    substitutes: tuple[str, ...] = ()
    _cache: dict = field(default_factory=dict, init=False, compare=False, hash=False, repr=False)

    def device(self, name: str) -> DeviceSpec:
        for d in self.devices:
            if d.name == name:
                return d
        raise ProfileError(f"device: no device named {name!r}")

    def signals_of(self, device: str) -> tuple[Signal, ...]:
        """The device's signals, by table and address."""
        return tuple(s for s in self.regmap.signals if s.device == device)

    def bits(self, name: str) -> dict[str, int]:
        """{meaning: mask} of a bit word: its profile's bits, else the native ones."""
        s = self.regmap[name]
        return dict(s.bits or NATIVE_BITS.get(name, ()))

    def plans(self) -> tuple[DevicePlan, ...]:
        """One plan per device (in the devices' order): the cycle's transfers."""
        p = self._cache.get("plans")
        if p is None:
            p = self._cache["plans"] = tuple(
                _plan_device(d, self.signals_of(d.name)) for d in self.devices)
        return p

    def plan(self, device: str) -> DevicePlan:
        for p in self.plans():
            if p.device.name == device:
                return p
        raise ProfileError(f"device: no device named {device!r}")

    def single_transfer(self, name: str, write: bool = False) -> Transfer:
        """A transfer of one signal alone (connect-time config, probing): FC3/4/1/2 to read;
        FC16 (FC6 for one word where the device lacks 16) or FC15/FC5 to write."""
        s = self.regmap[name]
        d = self.device(s.device)
        if not write:
            fn = READ_FC[s.table]
        elif s.table is Table.COIL:
            fn = 15 if 15 in d.functions else 5
        else:
            fn = 16 if (16 in d.functions or s.words > 1) else 6
        return Transfer(s.device, s.table, fn, s.address, s.words, (name,))

    def _codecs(self, t: Transfer) -> tuple:
        c = self._cache.get(t)
        if c is None:
            m = self.regmap
            c = self._cache[t] = tuple((n, m[n].address - t.address, _make_codec(m[n]))
                                       for n in t.signals)
        return c

    def encode_transfer(self, t: Transfer, values: Mapping[str, float]) -> list[int]:
        """The words (bits: 0/1) of a write transfer; ``values`` has every signal of ``t``."""
        words = [0] * t.count
        for name, off, c in self._codecs(t):
            try:
                v = values[name]
            except KeyError:
                raise RegisterMapError(f"{self.name}: no value for {name}") from None
            w = _encode(c, v)
            words[off:off + len(w)] = w
        return words

    def decode_transfer(self, t: Transfer, words: Sequence[int]) -> dict[str, float]:
        """{signal: engineering value} of the words (bits) read by ``t`` (at least t.count)."""
        if len(words) < t.count:
            raise RegisterMapError(f"{self.name}: {t.device} @{t.address}: need {t.count} "
                                   f"words, got {len(words)}")
        return {name: _decode(c, words, off) for name, off, c in self._codecs(t)}


# ---- planning -------------------------------------------------------------------------------


def _groups(sig: Sequence[Signal], max_count: int, max_gap: int) -> list[list[Signal]]:
    out: list[list[Signal]] = []
    for s in sorted(sig, key=lambda s: s.address):
        if out:
            g = out[-1]
            if s.address - g[-1].end <= max_gap and s.end - g[0].address <= max_count:
                g.append(s)
                continue
        out.append([s])
    return out


def _transfer(dev: DeviceSpec, g: Sequence[Signal], fn: int) -> Transfer:
    a = g[0].address
    return Transfer(dev.name, g[0].table, fn, a, g[-1].end - a, tuple(s.name for s in g))


def _fn_name(fns) -> str:
    return "[" + ", ".join(str(f) for f in sorted(fns)) + "]"


def _plan_device(dev: DeviceSpec, sig: Sequence[Signal]) -> DevicePlan:
    fns = dev.functions
    writes: list[Transfer] = []
    reads: list[Transfer] = []
    for table in (Table.HOLDING, Table.COIL):
        ws = [s for s in sig if s.block == "command" and s.table is table]
        if not ws:
            continue
        multi, single = (16, 6) if table is Table.HOLDING else (15, 5)
        if multi in fns:
            writes += [_transfer(dev, g, multi) for g in _groups(ws, WRITE_MAX[table], 0)]
        elif single in fns:
            for s in sorted(ws, key=lambda s: s.address):
                if s.words > 1:
                    raise ProfileError(
                        f"devices.{dev.name}.functions: {s.name} ({s.dtype.value}, {s.words} "
                        f"words) needs FC{multi}; the device lists {_fn_name(fns)}")
                writes.append(_transfer(dev, [s], single))
        else:
            raise ProfileError(f"devices.{dev.name}.functions: writing {ws[0].name} needs FC"
                               f"{single} or FC{multi}; the device lists {_fn_name(fns)}")
    for table in (Table.HOLDING, Table.INPUT, Table.COIL, Table.DISCRETE):
        rs = [s for s in sig if s.block == "input" and s.table is table]
        if not rs:
            continue
        fn = READ_FC[table]
        if fn not in fns:
            raise ProfileError(f"devices.{dev.name}.functions: reading {rs[0].name} "
                               f"({table.value}) needs FC{fn}; the device lists {_fn_name(fns)}")
        reads += [_transfer(dev, g, fn) for g in _groups(rs, READ_MAX[table], MAX_GAP_WORDS)]
    if 23 in fns:
        w = next((i for i, t in enumerate(writes) if t.table is Table.HOLDING), None)
        r = next((i for i, t in enumerate(reads) if t.table is Table.HOLDING), None)
        if (w is not None and r is not None and writes[w].count <= FC23_WRITE_MAX
                and reads[r].count <= FC23_READ_MAX):
            tw, tr = writes.pop(w), reads.pop(r)
            writes.insert(0, Transfer(tw.device, tw.table, 23, tw.address, tw.count, tw.signals))
            reads.insert(0, Transfer(tr.device, tr.table, 23, tr.address, tr.count, tr.signals))
    return DevicePlan(dev, tuple(writes), tuple(reads))


# ---- validation -----------------------------------------------------------------------------


def _check_signal(s: Signal, dev: DeviceSpec, watchdog_signals: set[str]) -> None:
    f = f"signals.{s.name}"
    role = role_access(s.name, watchdog_signals)
    if role is None:
        raise ProfileError(f"{f}.name: unknown role {s.name!r}; a signal is named by its role "
                           "(encoder1_counts, brake1_current_cmd_a, ...: see docs/profile.md)")
    access, _ = role
    if s.dtype is DType.BOOL and not s.table.is_bits:
        raise ProfileError(f"{f}.type: bool does not fit table {s.table.value} (bool is for "
                           "coil and discrete)")
    if s.dtype is not DType.BOOL and s.table.is_bits:
        raise ProfileError(f"{f}.type: {s.dtype.value} does not fit table {s.table.value} "
                           "(coils and discrete inputs are bool)")
    if access is not Access.R and not s.table.writable:
        raise ProfileError(f"{f}.table: {s.name} is written, but table {s.table.value} is "
                           "read-only (use holding or coil)")
    if s.name in _INT_ROLES and s.dtype not in _INT_TYPES:
        raise ProfileError(f"{f}.type: {s.name} needs an integer type (int16, uint16, int32, "
                           f"uint32), got {s.dtype.value}")
    if s.name in watchdog_signals and s.dtype not in _INT_TYPES:
        raise ProfileError(f"{f}.type: watchdog signal {s.name} needs an integer type, got "
                           f"{s.dtype.value}")
    if s.bits:
        allowed = BIT_ROLES.get(s.name)
        if allowed is None or s.dtype not in _INT_TYPES:
            raise ProfileError(f"{f}.bits: {s.name} ({s.dtype.value}) is not a bit word; bits "
                               f"go on {', '.join(sorted(BIT_ROLES)[:3])}, ... words")
        top = (1 << (16 * s.words)) - 1
        for k, m in s.bits:
            if k not in allowed[0]:
                raise ProfileError(f"{f}.bits.{k}: unknown bit; {s.name} takes "
                                   f"{', '.join(allowed[0])}")
            if isinstance(m, bool) or not isinstance(m, int) or not 0 < m <= top:
                raise ProfileError(f"{f}.bits.{k}: need a mask in 1..{top}, got {m!r}")
    need = BIT_ROLES.get(s.name, ((), ()))[1]
    for k in need:
        if not s.bit(k):
            raise ProfileError(f"{f}.bits: {s.name} needs the {k!r} bit")
    if not (s.scale == s.scale and s.scale != 0 and abs(s.scale) != float("inf")):
        raise ProfileError(f"{f}.scale: need a finite non-zero number, got {s.scale!r}")


def build_layout(name: str, devices: Sequence[DeviceSpec], signals: Sequence[Signal]
                 ) -> RigLayout:
    """Validate devices and signals as one rig and build its layout (one ProfileError line if
    the rig is bad). Each signal's ``unit_id`` is set to its device's unit."""
    by_name: dict[str, DeviceSpec] = {}
    for d in devices:
        if d.name in by_name:
            raise ProfileError(f"devices.{d.name}.name: device {d.name!r} defined twice")
        by_name[d.name] = d
        extra = set(d.functions) - FUNCTIONS
        if extra:
            raise ProfileError(f"devices.{d.name}.functions: unknown function code "
                               f"{min(extra)}; allowed {_fn_name(FUNCTIONS)}")
    if not devices:
        raise ProfileError("devices: need at least one device")
    wd = {d.watchdog_signal: d for d in devices if d.watchdog_signal}
    seen: dict[str, Signal] = {}
    used: dict[tuple[str, Table, int], str] = {}
    placed: list[Signal] = []
    for s in signals:
        if s.name in seen:
            raise ProfileError(f"signals.{s.name}.name: signal {s.name!r} defined twice")
        seen[s.name] = s
        dev = by_name.get(s.device)
        if dev is None:
            raise ProfileError(f"signals.{s.name}.device: unknown device {s.device!r}; the "
                               f"devices are {', '.join(by_name)}")
        if s.name in wd and wd[s.name].name != s.device:
            raise ProfileError(f"devices.{wd[s.name].name}.watchdog.signal: {s.name} is on "
                               f"device {s.device}, not {wd[s.name].name}")
        _check_signal(s, dev, set(wd))
        if not 0 <= s.address or s.end > 0x10000:
            raise ProfileError(f"signals.{s.name}.address: {s.address} + {s.words} words "
                               "leaves 0..65535")
        for a in range(s.address, s.end):
            key = (s.device, s.table, a)
            if key in used:
                raise ProfileError(f"signals.{s.name}.address: {s.table.value} {a} on device "
                                   f"{s.device} overlaps {used[key]}")
            used[key] = s.name
        access, block = role_access(s.name, wd)  # type: ignore[misc]
        placed.append(Signal(s.name, dev.unit, s.address, s.dtype, access, s.scale,
                             s.unit or role_unit(s.name), s.word_order, s.description, block,
                             s.table, s.byte_order, s.offset, s.device, s.bits))
    for wname, d in wd.items():
        if wname not in seen:
            raise ProfileError(f"devices.{d.name}.watchdog.signal: no signal named {wname!r}")
    for r in REQUIRED_ROLES:
        if r not in seen:
            raise ProfileError(f"signals: the controllers need {r}, and it is missing")
    for word, per in (("command", "control"), ("status", "status")):
        own = [f"brake{i}_{per}" for i in BRAKES if f"brake{i}_{per}" in seen]
        if own and word in seen:
            raise ProfileError(f"signals.{own[0]}.name: give either one {word!r} word or "
                               f"brake1..4_{per} words, not both")
        if own and len(own) != 4:
            miss = next(f"brake{i}_{per}" for i in BRAKES if f"brake{i}_{per}" not in seen)
            raise ProfileError(f"signals: {miss} is missing (per-brake {per} words need all "
                               "four brakes)")
    try:
        regmap = RegisterMap(name, placed)
    except RegisterMapError as exc:  # checked above; here only as a last guard
        raise ProfileError(f"signals: {exc}") from None
    subs = tuple(sub for role, sub in SUBSTITUTES if role not in seen)
    layout = RigLayout(name, tuple(devices), regmap, subs)
    for d in devices:  # connect-time signals need their function codes too
        for s in layout.signals_of(d.name):
            if s.block in ("config", "session"):
                fn = READ_FC[s.table] if s.access is Access.R else None
                if fn is not None and fn not in d.functions:
                    raise ProfileError(f"devices.{d.name}.functions: reading {s.name} needs FC"
                                       f"{fn}; the device lists {_fn_name(d.functions)}")
                if s.access is not Access.R:
                    t = layout.single_transfer(s.name, write=True)
                    if t.function not in d.functions:
                        raise ProfileError(
                            f"devices.{d.name}.functions: writing {s.name} needs FC"
                            f"{t.function}; the device lists {_fn_name(d.functions)}")
    layout.plans()  # refuses a function the cycle needs that a device lacks
    return layout
