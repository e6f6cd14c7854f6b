"""The JSON form of a rig's devices and signals (a profile's ``devices`` and ``signals``,
docs/profile.md): each parsed and checked field by field, refused with one
:class:`~brakebench.device.layout.ProfileError` line naming the field
(``devices.NAME.FIELD``, ``signals.NAME.FIELD``), and written back (:func:`device_doc`,
:func:`signal_doc`)."""

from __future__ import annotations

import math
from typing import Any

from .layout import FUNCTIONS, DeviceSpec, ProfileError
from .signals import Access, ByteOrder, DType, Signal, Table, WordOrder


def device_doc(d: DeviceSpec) -> dict[str, Any]:
    """A device in the profile's JSON form."""
    out: dict[str, Any] = {"name": d.name, "host": d.host, "port": d.port, "unit": d.unit,
                           "timeout_s": d.timeout_s, "functions": sorted(d.functions)}
    if d.watchdog_timeout_ms is not None:
        out["watchdog"] = {"timeout_ms": d.watchdog_timeout_ms}
        if d.watchdog_signal:
            out["watchdog"]["signal"] = d.watchdog_signal
    return out


def signal_doc(s: Signal) -> dict[str, Any]:
    """A signal in the profile's JSON form."""
    out: dict[str, Any] = {"name": s.name, "device": s.device, "table": s.table.value,
                           "address": s.address, "type": s.dtype.value}
    if s.words > 1:
        out["word_order"] = _WORD_ORDERS_INV[s.word_order]
    if s.byte_order is not ByteOrder.BIG:
        out["byte_order"] = s.byte_order.value
    if s.scale != 1.0:
        out["scale"] = s.scale
    if s.offset != 0.0:
        out["offset"] = s.offset
    if s.bits:
        out["bits"] = dict(s.bits)
    if s.unit:
        out["unit"] = s.unit
    if s.description:
        out["description"] = s.description
    return out


_WORD_ORDERS = {"high_first": WordOrder.HIGH_FIRST, "low_first": WordOrder.LOW_FIRST}
_WORD_ORDERS_INV = {v: k for k, v in _WORD_ORDERS.items()}
_TABLES = {t.value: t for t in Table}
_TYPES = {t.value: t for t in DType}
_BYTE_ORDERS = {b.value: b for b in ByteOrder}
DEVICE_FIELDS = ("name", "host", "port", "unit", "timeout_s", "functions", "watchdog",
                 "description")
SIGNAL_FIELDS = ("name", "device", "table", "address", "type", "word_order", "byte_order",
                 "scale", "offset", "bits", "unit", "description")


def known_fields(x: dict, allowed, where: str = "", listed: str | None = None) -> None:
    """Refuse a field of ``x`` that is not ``allowed`` (the first, sorted), naming it after
    ``where`` and listing the allowed ones (``listed``, else comma-separated)."""
    extra = set(x) - set(allowed)
    if extra:
        raise ProfileError(f"{where}{sorted(extra)[0]}: unknown field; allowed "
                           f"{', '.join(allowed) if listed is None else listed}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _name_of(x: Any, kind: str, i: int) -> str:
    n = x.get("name") if isinstance(x, dict) else None
    return f"{kind}.{n}" if isinstance(n, str) and n else f"{kind}[{i}]"


def _choice(x: dict, f: str, key: str, options: dict, default: str):
    v = x.get(key, default)
    if not isinstance(v, str) or v not in options:
        raise ProfileError(f"{f}.{key}: must be one of {', '.join(options)}, got {v!r}")
    return options[v]


def _parse_devices(docs: Any, timeout_default: float) -> tuple[DeviceSpec, ...]:
    if not isinstance(docs, list) or not docs:
        raise ProfileError("devices: need a non-empty list of device objects")
    out = []
    seen: dict[tuple[str, int, int], str] = {}
    for i, x in enumerate(docs):
        f = _name_of(x, "devices", i)
        if not isinstance(x, dict):
            raise ProfileError(f"{f}: must be an object")
        known_fields(x, DEVICE_FIELDS, f"{f}.")
        name = x.get("name")
        if not isinstance(name, str) or not name.strip() or name != name.strip():
            raise ProfileError(f"{f}.name: need a non-empty name without surrounding spaces")
        host = x.get("host", "127.0.0.1")
        if not isinstance(host, str) or not host or any(c.isspace() for c in host):
            raise ProfileError(f"{f}.host: need a host name or address, got {host!r}")
        port = x.get("port")
        if not _is_int(port) or not 1 <= port <= 65535:
            raise ProfileError(f"{f}.port: need an integer 1..65535, got {port!r}")
        unit = x.get("unit", 1)
        if not _is_int(unit) or not 0 <= unit <= 255:
            raise ProfileError(f"{f}.unit: need an integer 0..255, got {unit!r}")
        timeout = x.get("timeout_s", timeout_default)
        if not _is_num(timeout) or not 1e-4 <= timeout <= 10:
            raise ProfileError(f"{f}.timeout_s: must be in [0.0001, 10] s, got {timeout!r}")
        fns = x.get("functions", [3, 4, 6, 16])
        if (not isinstance(fns, list) or not fns or any(not _is_int(c) for c in fns)
                or not set(fns) <= FUNCTIONS):
            raise ProfileError(f"{f}.functions: need a list of function codes from "
                               f"{sorted(FUNCTIONS)}, got {fns!r}")
        wd = x.get("watchdog")
        wd_ms = wd_sig = None
        if wd is not None:
            if not isinstance(wd, dict) or set(wd) - {"timeout_ms", "signal"}:
                raise ProfileError(f'{f}.watchdog: need null or {{"timeout_ms": N}} (and '
                                   f'optionally "signal"), got {wd!r}')
            wd_ms = wd.get("timeout_ms")
            if not _is_int(wd_ms) or not 1 <= wd_ms <= 65535:
                raise ProfileError(f"{f}.watchdog.timeout_ms: need an integer 1..65535 ms, "
                                   f"got {wd_ms!r}")
            wd_sig = wd.get("signal")
            if wd_sig is not None and (not isinstance(wd_sig, str) or not wd_sig):
                raise ProfileError(f"{f}.watchdog.signal: need a signal name, got {wd_sig!r}")
        key = (host, port, unit)
        if key in seen:
            raise ProfileError(f"{f}.unit: {host}:{port} unit {unit} is device {seen[key]} "
                               "already (devices sharing a host:port need their own units)")
        seen[key] = name
        out.append(DeviceSpec(name, host, port, unit, float(timeout), frozenset(fns), wd_ms,
                              wd_sig))
    return tuple(out)


def _parse_signals(docs: Any, devices: tuple[DeviceSpec, ...]) -> tuple[Signal, ...]:
    if not isinstance(docs, list) or not docs:
        raise ProfileError("signals: need a non-empty list of signal objects")
    units = {d.name: d.unit for d in devices}
    out = []
    for i, x in enumerate(docs):
        f = _name_of(x, "signals", i)
        if not isinstance(x, dict):
            raise ProfileError(f"{f}: must be an object")
        known_fields(x, SIGNAL_FIELDS, f"{f}.")
        name = x.get("name")
        if not isinstance(name, str) or not name:
            raise ProfileError(f"{f}.name: need the signal's role name, got {name!r}")
        dev = x.get("device")
        if not isinstance(dev, str) or not dev:
            raise ProfileError(f"{f}.device: need a device name, got {dev!r}")
        table = _choice(x, f, "table", _TABLES, "holding")
        addr = x.get("address")
        if not _is_int(addr) or not 0 <= addr <= 65535:
            raise ProfileError(f"{f}.address: need an integer 0..65535, got {addr!r}")
        dtype = _choice(x, f, "type", _TYPES, "bool" if table.is_bits else "uint16")
        word_order = _choice(x, f, "word_order", _WORD_ORDERS, "high_first")
        byte_order = _choice(x, f, "byte_order", _BYTE_ORDERS, "big")
        scale = x.get("scale", 1.0)
        if not _is_num(scale) or scale == 0:
            raise ProfileError(f"{f}.scale: need a finite non-zero number, got {scale!r}")
        offset = x.get("offset", 0.0)
        if not _is_num(offset):
            raise ProfileError(f"{f}.offset: need a finite number, got {offset!r}")
        bits = x.get("bits", {})
        if not isinstance(bits, dict) or any(not _is_int(m) for m in bits.values()):
            raise ProfileError(f"{f}.bits: need an object {{meaning: integer mask}}, "
                               f"got {bits!r}")
        for k in ("unit", "description"):
            if not isinstance(x.get(k, ""), str):
                raise ProfileError(f"{f}.{k}: must be a string")
        out.append(Signal(name, units.get(dev, 0), addr, dtype, Access.R, float(scale),
                          x.get("unit", ""), word_order, x.get("description", ""), "input",
                          table, byte_order, float(offset), dev, tuple(bits.items())))
    return tuple(out)
