"""Register codec cost per control cycle: client pack/unpack and the emulator's reply path.

Run: ``.venv/bin/python bench/bench_emulator_codec.py [-n 20000] [--repeat 7]``

Times, in this process and without sockets, what one cycle of the 1 kHz loop spends on
register words (µs per call, median and min over ``--repeat`` runs of ``-n`` calls):

* ``pack_command`` / ``unpack_inputs`` (``brakebench.device.registers``, default map), and the
  per-signal reference versions ``pack_command_generic`` / ``unpack_inputs_generic``;
* ``ModbusDevice._command_words`` (clamp + pack) and the decode of one FC23 reply into a
  ``SensorFrame`` (``_frame_words`` where it exists, else ``_frame``);
* the emulator: ``EmulatedRig._refresh_inputs`` (sensors + image packing) and
  ``modbus_tcp.handle_pdu`` for one FC23 (write the command block, read the input block) on a
  realtime rig whose clock does not move (so no plant step is included: the reply path only).

Idle-core figures: run on a quiet machine; the CPU is shared otherwise (load is printed).
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import time


def _time(fn, n: int, repeat: int) -> tuple[float, float]:
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs), min(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=20000, help="calls per run (default 20000)")
    ap.add_argument("--repeat", type=int, default=7, help="runs (default 7)")
    args = ap.parse_args()

    from brakebench.control.design import load_design
    from brakebench.device import registers as R
    from brakebench.device.modbus import ModbusDevice
    from brakebench.device.profile import load_profile
    from brakebench.device.protocol import BrakeCommand
    from brakebench.emulator import modbus_tcp
    from brakebench.emulator.server import build_rig

    design = load_design("after")
    m = R.DEFAULT_MAP
    (rsp,) = m.input_spans()
    (wsp,) = m.command_spans()
    rig = build_rig(design="after", mode="realtime", now_s=0.0)
    rig._refresh_inputs()
    words = rig.image[rsp.unit_id][rsp.address : rsp.address + rsp.count]
    cmd = R.Command(True, 1234, (0.25, 1.5, 0.0, 0.75))
    bcmd = BrakeCommand((0.25, 1.5, 0.0, 0.75), 1234)
    dev = ModbusDevice("127.0.0.1", 1, load_profile(None, design.limits))
    blocks = {rsp.unit_id: (rsp.address, words)}
    hb = [0]

    def fc23_pdu() -> bytes:
        hb[0] = (hb[0] + 1) & 0xFFFF
        _, w = R.pack_command(R.Command(True, hb[0], (0.0,) * 4), m)[wsp.unit_id]
        return struct.pack(f">BHHHHB{len(w)}H", 23, rsp.address, rsp.count, wsp.address,
                           len(w), 2 * len(w), *w)

    pdus = [fc23_pdu() for _ in range(4096)]
    k = [0]

    def reply() -> None:
        k[0] = (k[0] + 1) & 4095
        modbus_tcp.handle_pdu(rig, wsp.unit_id, pdus[k[0]], 0.0)

    cases = [
        ("pack_command", lambda: R.pack_command(cmd, m)),
        ("unpack_inputs", lambda: R.unpack_inputs(blocks, m)),
    ]
    if hasattr(R, "pack_command_generic"):
        cases += [
            ("pack_command_generic", lambda: R.pack_command_generic(cmd, m)),
            ("unpack_inputs_generic", lambda: R.unpack_inputs_generic(blocks, m)),
        ]
    cases.append(("ModbusDevice._command_words", lambda: dev._command_words(bcmd)))
    if hasattr(dev, "_frame_words"):
        cases.append(("ModbusDevice._frame_words", lambda: dev._frame_words(words)))
    cases.append(("ModbusDevice._frame", lambda: dev._frame(blocks)))
    cases += [
        ("EmulatedRig._refresh_inputs", rig._refresh_inputs),
        ("handle_pdu FC23 (realtime, no step)", reply),
    ]
    print(f"register codec, {args.n} calls x {args.repeat} runs, "
          f"load {os.getloadavg()[0]:.2f} (1 min)")
    print(f"{'us per call':38s} {'median':>8s} {'min':>8s}")
    for name, fn in cases:
        med, lo = _time(fn, args.n, args.repeat)
        print(f"{name:38s} {med:8.2f} {lo:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
