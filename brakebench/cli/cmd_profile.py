"""``brakebench profile check FILE``: validate a device profile offline and print its tables.

Nothing is sent to any device. Prints the devices (host, port, unit, timeout, function codes,
watchdog), the signals (device, table, address, type, orders, scale, offset, engineering unit,
the function codes the bench uses for each, bits), the cycle plan (the Modbus requests of one
control cycle, per device) and the substitutes the rig needs for brakebench-only registers. A
built-in map (``register_map``) prints its signal table by unit. A bad profile: one line naming
the field and the reason, exit 2 (docs/profile.md lists the refusals).
"""

from __future__ import annotations

import argparse

_SUBSTITUTE_TEXT = {
    "host_time": "no plant_time_us: t_s from the host's monotonic clock at the read",
    "read_success": "no sample_counter: the count advances on every complete, successful read",
    "device_timeouts": "no heartbeat: nothing is written for it; each device's own watchdog and "
                       "the per-device timeouts stand in",
    "no_echo_check": "no heartbeat_echo: the echo is not checked",
}


def _table(cols: list[str], rows: list[list[str]], indent: str = "  ") -> list[str]:
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(cols)]
    out = [indent + "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
    out.append(indent + "  ".join("-" * w for w in widths))
    for r in rows:
        out.append(indent + "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True))
                   .rstrip())
    return out


def _num(x: float) -> str:
    return f"{x:g}"


def _addr(a: int) -> str:
    return f"{a} (0x{a:04X})"


def _fc(fns) -> str:
    return ",".join(str(f) for f in sorted(fns))


def check_text(profile) -> str:
    """The tables ``profile check`` prints for a loaded profile."""
    from brakebench.device.layout import READ_FC

    lay = profile.layout()
    lines: list[str] = []
    if lay is None:
        m = profile.regmap()
        lines.append(f"profile {profile.name}: built-in register map {m.name!r} "
                     f"({len(m.signals)} signals; docs/registers.md)")
        rows = [[str(s.unit_id), _addr(s.address), s.dtype.value,
                 s.word_order.name.lower() if s.words > 1 else "", _num(s.scale), s.unit,
                 s.access.value, s.block, s.name] for s in m]
        lines += _table(["unit", "address", "type", "word order", "scale", "unit", "access",
                         "block", "signal"], rows)
        return "\n".join(lines) + "\n"
    plans = lay.plans()
    used: dict[str, set[int]] = {}
    for p in plans:
        for t in p.writes + p.reads:
            for n in t.signals:
                used.setdefault(n, set()).add(t.function)
    lines.append(f"profile {profile.name}: {len(lay.devices)} device"
                 f"{'s' if len(lay.devices) != 1 else ''}, {len(lay.regmap.signals)} signals, "
                 f"{sum(p.requests for p in plans)} Modbus requests per cycle")
    lines.append("")
    lines.append("devices")
    rows = []
    for d in lay.devices:
        wd = "none" if d.watchdog_timeout_ms is None else (
            f"{d.watchdog_timeout_ms} ms" + (f" (written to {d.watchdog_signal})"
                                             if d.watchdog_signal else " (its own)"))
        rows.append([d.name, f"{d.host}:{d.port}", str(d.unit), _num(d.timeout_s),
                     _fc(d.functions), wd])
    lines += _table(["device", "address", "unit", "timeout_s", "functions", "watchdog"], rows)
    lines.append("")
    lines.append("signals (engineering value = raw * scale + offset)")
    rows = []
    for d in lay.devices:
        for s in lay.signals_of(d.name):
            if s.name in used:
                fcs = used[s.name]
            elif s.access.value == "r":
                fcs = {READ_FC[s.table]}
            else:
                fcs = {lay.single_transfer(s.name, write=True).function}
            order = ""
            if s.words > 1:
                order = "high_first" if s.word_order.name == "HIGH_FIRST" else "low_first"
            if s.byte_order.value != "big":
                order = (order + " " if order else "") + "bytes swapped"
            bits = " ".join(f"{k}=0x{m:X}" for k, m in s.bits)
            when = {"command": "cycle", "input": "cycle"}.get(s.block, "connect")
            rows.append([s.name, d.name, s.table.value, _addr(s.address), s.dtype.value, order,
                         _num(s.scale), _num(s.offset), s.unit, s.access.value, when,
                         _fc(fcs), bits])
    lines += _table(["signal", "device", "table", "address", "type", "order", "scale",
                     "offset", "unit", "access", "when", "FC", "bits"], rows)
    lines.append("")
    lines.append("cycle plan (per device, in order; an FC23 write and read are one request)")
    rows = []
    for p in plans:
        for t in p.writes + p.reads:
            kind = "write" if t.is_write or (t.function == 23 and t in p.writes) else "read"
            if t.function == 23:
                kind += " (FC23 pair)"
            rows.append([p.device.name, f"FC{t.function}", kind, t.table.value,
                         _addr(t.address), str(t.count), " ".join(t.signals)])
    lines += _table(["device", "function", "kind", "table", "address", "count", "signals"],
                    rows)
    lines.append("")
    if lay.substitutes:
        lines.append("substitutes (brakebench-only registers this rig lacks)")
        lines += [f"  {x}: {_SUBSTITUTE_TEXT.get(x, '')}" for x in lay.substitutes]
    else:
        lines.append("substitutes: none (the rig has every brakebench-only register)")
    return "\n".join(lines) + "\n"


def cmd_profile_check(args: argparse.Namespace) -> int:
    from brakebench.device.profile import load_profile

    profile = load_profile(args.file)  # a ProfileError (ValueError): one line, exit 2
    print(check_text(profile), end="")
    print(f"profile {args.file}: ok")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile", help="device profiles: check one offline")
    s = p.add_subparsers(dest="profile_command", metavar="COMMAND", required=True,
                         parser_class=type(p))
    c = s.add_parser("check", help="validate a profile offline; print its devices, signals, "
                                   "cycle plan and substitutes")
    c.add_argument("file", metavar="FILE", help="device profile JSON")
    c.set_defaults(func=cmd_profile_check)
