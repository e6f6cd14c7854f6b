"""``brakebench probe --profile FILE [--write-zero]``: commissioning a rig from its profile.

Connects to every device of the profile, reads every signal once (each alone, with the
device's own read function; write-only roles are read back where the device lets them be) and
prints them in engineering units, with the encoder angles the loop would compute from them.
Writes nothing, unless ``--write-zero``: then, before reading, zero current and enable off to
every amplifier (the same write the bench makes to release the brakes); or ``--current B:A``
(commissioning, one brake at a time): brake B alone at A amperes, enable on, for ``--seconds``,
then zero current and enable off whatever happens.
"""

from __future__ import annotations

import argparse
import math

#: native bit words (their bits are the native ones where a profile gives none)
BIT_WORDS = ("command", "status", "faults")


def cmd_probe(args: argparse.Namespace) -> int:
    from brakebench.device.multidevice import MultiDevice
    from brakebench.device.profile import load_profile
    from brakebench.device.protocol import RELEASE, BrakeCommand

    profile = load_profile(args.profile)
    layout = profile.layout()
    if layout is None:
        raise ValueError(f"--profile: {args.profile} has no devices (a built-in register map: "
                         "`brakebench run --rig modbus://HOST:PORT` talks to it)")
    if args.timeout_s is not None and not 1e-4 <= args.timeout_s <= 10:
        raise ValueError(f"--timeout-s: must be in [0.0001, 10] s, got {args.timeout_s:g}")
    hold = _parse_current(args.current, profile) if args.current else None
    if hold is not None and not 0.1 <= args.seconds <= 60:
        raise ValueError(f"--seconds: must be in [0.1, 60] s, got {args.seconds:g}")
    dev = MultiDevice(layout, profile, timeout_s=args.timeout_s)
    dev.connect()
    try:
        if args.write_zero:
            dev.write(BrakeCommand(RELEASE, 0, enable=False))
        if hold is not None:
            _hold_current(dev, hold, args.seconds, profile)
        values = dev.read_every_signal()
    finally:
        if hold is not None:  # whatever happened: zero current, enable off
            try:
                dev.release(BrakeCommand(RELEASE, 0, enable=False))
            finally:
                dev.close()
        else:
            dev.close()
    print(f"profile {profile.name}: {len(layout.devices)} devices"
          + ("; wrote zero current and enable off to every amplifier" if args.write_zero
             else "; nothing written"))
    print(f"  {'signal':<22} {'device':<10} {'table':<8} {'address':>7}  {'type':<7} "
          f"{'value':>14}  unit")
    for d in layout.devices:
        for s in layout.signals_of(d.name):
            v = values.get(s.name)
            bits = layout.bits(s.name) if s.bits or s.name in BIT_WORDS else {}
            text = "(not readable)" if v is None else _fmt(v, bits)
            print(f"  {s.name:<22} {d.name:<10} {s.table.value:<8} {s.address:>7}  "
                  f"{s.dtype.value:<7} {text:>14}  {s.unit}")
    cpr = profile.encoder_counts_per_rev
    angles = []
    for i in range(4):
        c = values.get(f"encoder{i + 1}_counts")
        if c is None:
            angles.append("-")
            continue
        th = profile.encoder_sign[i] * c * 2 * math.pi / cpr + profile.encoder_offset_rad[i]
        angles.append(f"θB{i + 1} {th:+.4f} rad ({math.degrees(th):+.2f}°)")
    print("  angles (sign · counts · 2π/" + f"{cpr} + offset): " + ", ".join(angles))
    fx, fy = values.get("force_x_n"), values.get("force_y_n")
    if fx is not None and fy is not None:
        fs = profile.force_scale
        print(f"  handle force: Fx {fx * fs[0]:+.3f} N, Fy {fy * fs[1]:+.3f} N")
    print("  substitutes: " + (", ".join(layout.substitutes) or "none"))
    return 0


def _parse_current(text: str, profile) -> tuple[int, float]:
    try:
        b, a = text.split(":")
        brake, amps = int(b), float(a)
    except ValueError:
        raise ValueError(f"--current: need BRAKE:AMPS (e.g. 2:0.3), got {text!r}") from None
    if brake not in (1, 2, 3, 4):
        raise ValueError(f"--current: brake must be 1..4, got {brake}")
    top = profile.current_max_a[brake - 1]
    if not (math.isfinite(amps) and 0 < amps <= top):
        raise ValueError(f"--current: amps must be in (0, {top:g}] (the profile's current_max_a "
                         f"of brake {brake}), got {amps:g}")
    return brake, amps


def _hold_current(dev, hold: tuple[int, float], seconds: float, profile) -> None:
    """Brake ``hold[0]`` alone at ``hold[1]`` A (enable on, every other current zero), one
    exchange every 20 ms (within any amplifier's watchdog) for ``seconds``; prints the
    measured currents of all four brakes."""
    import time

    from brakebench.device.protocol import BrakeCommand

    brake, amps = hold
    cur = tuple(amps if i == brake - 1 else 0.0 for i in range(4))
    meas: list[tuple[float, ...]] = []
    t_end = time.monotonic() + seconds
    hb = 0
    while time.monotonic() < t_end:
        hb = (hb + 1) & 0xFFFF
        meas.append(dev.exchange(BrakeCommand(cur, hb, enable=True)).current_a)
        time.sleep(0.02)
    last = meas[len(meas) // 2:]  # the second half: settled
    mean = [sum(m[i] for m in last) / len(last) for i in range(4)]
    print(f"held brake {brake} at {amps:g} A for {seconds:g} s ({len(meas)} exchanges); "
          "measured current, mean of the second half: "
          + ", ".join(f"B{i + 1} {mean[i]:.3f} A" for i in range(4))
          + ("" if "commanded_current" not in dev.info()["substitutes"]
             else " (the rig has no measured currents: these are the commands)"))


def _fmt(v, bits: dict) -> str:
    if bits:
        on = [k for k, m in bits.items() if int(v) & m]
        return f"0x{int(v):04x}" + (f" {'+'.join(on)}" if on else "")
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("probe", help="read every signal of a profile's devices once (writes "
                                     "nothing unless --write-zero)")
    p.add_argument("--profile", required=True, help="device profile JSON with devices")
    p.add_argument("--write-zero", action="store_true",
                   help="first write zero current and enable off to every amplifier")
    p.add_argument("--current", metavar="BRAKE:AMPS",
                   help="commissioning: enable and drive one brake alone at AMPS (at most the "
                        "profile's current_max_a) for --seconds, printing the measured currents;"
                        " zero current and enable off after, whatever happens")
    p.add_argument("--seconds", type=float, default=2.0,
                   help="how long --current holds (default 2 s)")
    p.add_argument("--timeout-s", type=float, default=None,
                   help="reply timeout per request (default: each device's timeout_s)")
    p.set_defaults(func=cmd_probe)
