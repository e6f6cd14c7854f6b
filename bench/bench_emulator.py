"""Benchmark of the plant emulator: speed/accuracy per step size, integrator and fidelity; extremes;
the three targets. Prints markdown tables (copied into docs/emulator.md).

    .venv/bin/python bench/bench_emulator.py            # everything (~5 min on 2 cores)
    .venv/bin/python bench/bench_emulator.py --quick    # no 1 us rows, a 60 s "hour"
    .venv/bin/python bench/bench_emulator.py --only targets   # one section

The scene is the paper's Sec. 8 wall following: the wall x = 0.3 m (normal -x), the hand moves
to x = 0.31 m, then presses +x with 8 N while moving along -y at 0.05 m/s. The brakes are driven
at 1 kHz by a simple stand-in controller (the bench must not depend on control/): while the
handle (from the encoders) penetrates the wall, brakes 1 and 2 get a current proportional to
the penetration (2 A per 0.1 mm), so the handle sticks and slips along the wall. Trajectory
error is the largest handle-position difference at the 1 kHz samples against the implicit
integrator at the finest step. Figures are wall-clock on a shared 2-core machine: noisy.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import struct
import sys
import time
from pathlib import Path

from brakebench.control.design import load_design
from brakebench.control.experiment import Fidelity, parse_hand
from brakebench.device import registers as R
from brakebench.emulator import sensors
from brakebench.emulator.plant import Plant, PlantCommand, PlantConfig, PlantState

DESIGN = load_design("after")
WALL_X = 0.3
HAND_DOC = {
    "start_m": [0.28, 0.12],
    "stiffness_n_per_m": 400.0,
    "damping_ns_per_m": 10.0,
    "segments": [
        {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
        {
            "kind": "follow_wall",
            "direction": [0.0, -1.0],
            "speed_m_per_s": 0.05,
            "duration_s": 0.8,
            "press_n": [8.0, 0.0],
        },
    ],
}
HAND = parse_hand(HAND_DOC)
DURATION_S = HAND.duration_s  # 1.4 s
CONTROL_DT = 1e-3


def measured_position(plant: Plant, state: PlantState) -> tuple[float, float]:
    """Handle position from the (possibly quantised) encoder angles: Phi = M^-1 theta_B."""
    tb = sensors.encoder_angles_rad(plant, state)
    k1, _, k3, _ = DESIGN.k
    l1, _, _, _, l5 = DESIGN.l_m
    t1 = k1 * tb[0]
    t3 = k3 * (tb[2] - t1)
    return (l1 * math.cos(t1) + l5 * math.cos(t1 + t3), l1 * math.sin(t1) + l5 * math.sin(t1 + t3))


def controller(px: float) -> tuple[float, float, float, float]:
    pen = px - WALL_X
    i = min(2.0, max(0.0, pen * 2e4))
    return (i, i, 0.0, 0.0)


def run(cfg: PlantConfig, dt: float, duration_s: float = DURATION_S, hand=HAND, seed: int = 0):
    import random

    plant = Plant(DESIGN, hand, cfg)
    s = plant.initial_state()
    rng = random.Random(seed)
    sub = max(1, round(CONTROL_DT / dt))
    h = CONTROL_DT / sub
    n = round(duration_s / CONTROL_DT)
    traj = []
    vmax = 0.0
    ok = True
    step = plant.step
    t0 = time.perf_counter()
    for _ in range(n):
        px, _ = measured_position(plant, s)
        sensors.force_reading(plant, s, rng)
        cmd = PlantCommand(controller(px))
        for _ in range(sub):
            s = step(s, cmd, h)
        traj.append(s.position_m)
        vmax = max(vmax, abs(s.v[0]), abs(s.v[1]))
        if not all(math.isfinite(x) for x in (*s.q, *s.v)):
            ok = False
            break
    wall = time.perf_counter() - t0
    return traj, wall, ok, vmax, s


def err_mm(a, b) -> float:
    if len(a) != len(b):
        return math.inf
    return 1e3 * max(math.hypot(p[0] - q[0], p[1] - q[1]) for p, q in zip(a, b, strict=True))


def stick_drift_mm(cfg: PlantConfig, dt: float, seconds: float = 0.5) -> float:
    """All brakes at 2 A, the hand presses 4 N along +x: the exact answer is no motion."""
    hold = {"kind": "hold", "duration_s": seconds, "press_n": [4.0, 0.0]}
    hand = parse_hand({"start_m": [0.28, 0.12], "stiffness_n_per_m": 400.0,
                       "damping_ns_per_m": 0.0, "segments": [hold]})
    plant = Plant(DESIGN, hand, cfg)
    s = plant.initial_state()
    x0, y0 = s.position_m
    cmd = PlantCommand((2.0,) * 4)
    for _ in range(round(seconds / dt)):
        s = plant.step(s, cmd, dt)
    return 1e3 * math.hypot(s.position_m[0] - x0, s.position_m[1] - y0)


def speed_accuracy(quick: bool) -> None:
    steps = [1e-5, 1e-4, 2.5e-4, 5e-4, 1e-3] if quick else [1e-6, 1e-5, 1e-4, 2.5e-4, 5e-4, 1e-3]
    ref_dt = steps[0]
    ref, *_ = run(PlantConfig(), ref_dt)
    # the reference's own convergence: the same run at half its step
    half, *_ = run(PlantConfig(), ref_dt / 2, DURATION_S if ref_dt >= 1e-5 else 0.2)
    ref_change_mm = err_mm(half, ref[: len(half)])
    fids = {
        "kinematic": Fidelity(level="kinematic", encoder_quantisation=True),
        "rigid": Fidelity(level="rigid", encoder_quantisation=False),
        "rigid+lag+quant+noise": Fidelity(
            level="rigid", brake_lag=True, encoder_quantisation=True, sensor_noise=True
        ),
    }
    print(
        f"\n### Speed and accuracy (Sec. 8 wall scene, {DURATION_S:.1f} s simulated; reference: "
        f"implicit, rigid, dt = {ref_dt * 1e6:g} us; its change at dt = {ref_dt * 5e5:g} us: "
        f"{ref_change_mm:.4f} mm)\n"
    )
    print(
        "| dt | integrator | fidelity | simulated [s] | real-time factor | wall s per sim s "
        "| max error vs ref [mm] | held handle drift [mm] "
        "| max speed [rad/s] | verdict |"
    )
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---|")
    for dt in steps:
        for fname, fid in fids.items():
            for integ in ("implicit", "karnopp"):
                if fname == "kinematic" and integ == "karnopp":
                    continue  # no dynamics, no friction integration
                sim = DURATION_S if dt >= 1e-5 else 0.2  # 1 us rows: first 0.2 s only
                traj, wall, ok, vmax, _ = run(PlantConfig(fidelity=fid, integrator=integ), dt, sim)
                e = err_mm(traj, ref[: len(traj)])
                rtf = sim / wall
                drift = stick_drift_mm(PlantConfig(fidelity=fid, integrator=integ), dt,
                                       0.5 if dt >= 1e-5 else 0.05)
                if not ok or vmax > 100:
                    verdict = "UNSTABLE"
                elif drift > 0.1:
                    verdict = "no stick (creeps)"
                elif e > 5.0:
                    verdict = "inaccurate (> 5 mm)"
                else:
                    verdict = "ok"
                if dt == ref_dt and fname == "rigid" and integ == "implicit":
                    verdict = "reference"
                label = "-" if fname == "kinematic" else integ
                print(
                    f"| {dt * 1e6:g} us | {label} | {fname} | {sim:g} | {rtf:.2f}x | {1 / rtf:.3f} "
                    f"| {e:.3f} | {'-' if fname == 'kinematic' else f'{drift:.3f}'} | "
                    f"{vmax:.3g} | {verdict} |"
                )
            sys.stdout.flush()


def components() -> None:
    dt = 1e-3
    base_cfg = PlantConfig(fidelity=Fidelity(level="rigid", encoder_quantisation=False))
    base, *_ = run(base_cfg, dt)
    print("\n### What each component costs and changes (dt = 1 ms, implicit; median of 5 runs)\n")
    print("| configuration | real-time factor | change of trajectory vs plain rigid [mm] |")
    print("|---|---:|---:|")
    rows = [
        ("kinematic", Fidelity(level="kinematic", encoder_quantisation=False)),
        ("rigid", Fidelity(level="rigid", encoder_quantisation=False)),
        (
            "rigid + brake lag (5 ms)",
            Fidelity(level="rigid", brake_lag=True, encoder_quantisation=False),
        ),
        ("rigid + encoder quantisation", Fidelity(level="rigid", encoder_quantisation=True)),
        (
            "rigid + sensor noise",
            Fidelity(level="rigid", encoder_quantisation=False, sensor_noise=True),
        ),
        (
            "rigid + all three",
            Fidelity(level="rigid", brake_lag=True, encoder_quantisation=True, sensor_noise=True),
        ),
    ]
    for name, fid in rows:
        walls = []
        for _ in range(5):
            traj, wall, *_ = run(PlantConfig(fidelity=fid), dt)
            walls.append(wall)
        print(
            f"| {name} | {DURATION_S / statistics.median(walls):.1f}x | {err_mm(traj, base):.3f} |"
        )


def extremes(quick: bool) -> None:
    print("\n### Extremes (implicit, rigid, dt = 1 ms unless stated)\n")
    print("| case | result |")
    print("|---|---|")
    # saturation: 10 A demanded, torque capped at T_max
    plant = Plant(DESIGN, HAND, PlantConfig())
    s = plant.initial_state()
    for _ in range(1000):
        s = plant.step(s, PlantCommand((10.0,) * 4), 1e-3)
    print(
        f"| brake currents 10 A (torque saturates at {DESIGN.limits.brake_torque_max_nm[0]} N m), "
        f"1 s | torque {s.torque_nm}, v = {s.v}, finite |"
    )
    for dt in (1e-3, 1e-2):
        plant = Plant(DESIGN, HAND, PlantConfig(integrator="karnopp"))
        s = plant.initial_state()
        vmax = 0.0
        for k in range(int(1.0 / dt)):
            s = plant.step(s, PlantCommand((2.0,) * 4 if k % 2 else (0.0,) * 4), dt)
            vmax = max(vmax, abs(s.v[0]), abs(s.v[1]))
        s2 = Plant(DESIGN, HAND, PlantConfig()).initial_state()
        p2 = Plant(DESIGN, HAND, PlantConfig())
        vmax2 = 0.0
        for k in range(int(1.0 / dt)):
            s2 = p2.step(s2, PlantCommand((2.0,) * 4 if k % 2 else (0.0,) * 4), dt)
            vmax2 = max(vmax2, abs(s2.v[0]), abs(s2.v[1]))
        print(
            f"| brakes toggled 0 / 2 A every step, dt = {dt * 1e3:g} ms | max speed: implicit "
            f"{vmax2:.3g} rad/s, Karnopp {vmax:.3g} rad/s |"
        )
    # reach boundary and collinear links: the hand drags the handle out of the workspace
    for name in ("after", "before"):
        d = load_design(name)
        hand = parse_hand(
            {
                "start_m": [0.28, 0.12],
                "stiffness_n_per_m": 2000.0,
                "segments": [
                    {"kind": "line", "to_m": [0.9, 0.6], "speed_m_per_s": 1.0},
                    {"kind": "line", "to_m": [0.0, 0.0], "speed_m_per_s": 1.0},
                ],
            }
        )
        plant = Plant(d, hand, PlantConfig())
        s = plant.initial_state()
        dmin = math.inf
        rmax = 0.0
        for _ in range(3000):
            s = plant.step(s, PlantCommand((0.0,) * 4), 1e-3)
            dmin = min(dmin, abs(s.kin.D))
            rmax = max(rmax, math.hypot(*s.position_m))
        print(
            f"| {name}: hand drags the handle to (0.9, 0.6) m then to O, 3 s | stops hit "
            f"{s.limit_hits}, max reach {rmax:.4f} m (l1+l5 = {d.l_m[0] + d.l_m[4]:.3f}), "
            f"min abs D {dmin:.2e} m^2, finite |"
        )
    for v in (0.0, 1e-12, -1e-12):
        for integ in ("implicit", "karnopp"):
            plant = Plant(DESIGN, HAND, PlantConfig(integrator=integ))
            s = plant.initial_state()._replace(v=(v, -v))
            s = plant.step(s, PlantCommand((0.5, 0.0, 0.5, 0.0)), 1e-3)
            print(f"| q_dot = ({v:g}, {-v:g}) rad/s, {integ} | v after one step {s.v} |")
    # one simulated hour: circles with the brakes released
    hour = 60.0 if quick else 3600.0
    turns = hour * 0.1 / (2 * math.pi * 0.03)
    n_seg = math.ceil(turns / 100)  # the schema allows at most 100 turns per segment
    seg = {"kind": "circle", "center_m": [0.3, 0.05], "radius_m": 0.03, "speed_m_per_s": 0.1,
           "turns": turns / n_seg}
    circle = parse_hand({"start_m": [0.33, 0.05], "segments": [seg] * n_seg})
    plant = Plant(DESIGN, circle, PlantConfig())
    s = plant.initial_state()
    errs = []
    t0 = time.perf_counter()
    n = int(hour / 1e-3)
    period_steps = round(2 * math.pi * 0.03 / 0.1 / 1e-3)
    for k in range(n):
        s = plant.step(s, PlantCommand((0.0,) * 4), 1e-3)
        if (k + 1) % period_steps == 0:
            tg = plant.hand.at(s.t_s)
            errs.append(math.hypot(s.position_m[0] - tg.x_m, s.position_m[1] - tg.y_m))
    wall = time.perf_counter() - t0
    finite = all(math.isfinite(x) for x in (*s.q, *s.v))
    print(
        f"| {hour:g} s simulated (circle r = 30 mm at 0.1 m/s, brakes off) | finite: {finite}; "
        f"lag behind the target at turn 1 {errs[0] * 1e3:.3f} mm, at the last turn "
        f"{errs[-1] * 1e3:.3f} mm; plant time error {abs(s.t_s - hour):.2e} s; "
        f"{wall:.0f} s wall |"
    )


def target_plant_alone() -> None:
    walls = []
    for _ in range(5):
        _, wall, *_ = run(PlantConfig(), 1e-3)
        walls.append(wall)
    med = statistics.median(walls)
    print(
        f"| plant alone, rigid, implicit, default 1 ms step, Sec. 8 scene | >= 20x | "
        f"{DURATION_S / med:.1f}x (median of 5; min {DURATION_S / max(walls):.1f}x) |"
    )


def _fc23_client(port: int):
    from pymodbus.client import ModbusTcpClient

    c = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    c.connect()
    return c


def target_lockstep_modbus(script: Path) -> None:
    from brakebench.emulator.server import spawn_emulator_process

    (ws,) = R.DEFAULT_MAP.command_spans()
    (rs,) = R.DEFAULT_MAP.input_spans()
    rates = []
    for _ in range(3):
        with spawn_emulator_process(mode="lockstep", script=str(script)) as emu:
            c = _fc23_client(emu.port)
            n = round(DURATION_S / CONTROL_DT)
            cpr = DESIGN.limits.encoder_counts_per_rev
            px = 0.28
            t0 = time.perf_counter()
            for k in range(n):
                _, words = R.pack_command(R.Command(True, k + 1, controller(px)))[1]
                rr = c.readwrite_registers(
                    read_address=rs.address,
                    read_count=rs.count,
                    write_address=ws.address,
                    values=words,
                    device_id=1,
                )
                inp = R.unpack_inputs({1: (rs.address, rr.registers)})
                t1 = DESIGN.k[0] * inp.encoder_counts[0] * 2 * math.pi / cpr
                t3 = DESIGN.k[2] * (inp.encoder_counts[2] * 2 * math.pi / cpr - t1)
                px = DESIGN.l_m[0] * math.cos(t1) + DESIGN.l_m[4] * math.cos(t1 + t3)
            rates.append(DURATION_S / (time.perf_counter() - t0))
            c.close()
    print(
        f"| Sec. 8 scene in lockstep over Modbus TCP (emulator process, pymodbus client, one "
        f"FC23 per 1 ms period) | >= 1x | {statistics.median(rates):.2f}x (median of 3: "
        f"{', '.join(f'{r:.2f}' for r in rates)}) |"
    )


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def target_realtime(script: Path, seconds: float) -> None:
    from brakebench.emulator.server import spawn_emulator_process

    (ws,) = R.DEFAULT_MAP.command_spans()
    (rs,) = R.DEFAULT_MAP.input_spans()
    for step_s in (2.5e-4, 1e-4):
        with spawn_emulator_process(
            mode="realtime", script=str(script), plant_step_s=step_s
        ) as emu:
            c = _fc23_client(emu.port)
            cpu0 = _cpu_s(emu.pid)
            t_start = time.perf_counter()
            nxt = t_start
            k = 0
            first = None
            while True:
                now = time.perf_counter()
                if now - t_start >= seconds:
                    break
                k += 1
                _, words = R.pack_command(R.Command(True, k & 0xFFFF, (0.0,) * 4))[1]
                rr = c.readwrite_registers(
                    read_address=rs.address,
                    read_count=rs.count,
                    write_address=ws.address,
                    values=words,
                    device_id=1,
                )
                inp = R.unpack_inputs({1: (rs.address, rr.registers)})
                if first is None:
                    first = inp
                nxt += 1e-3
                delay = nxt - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            wall = time.perf_counter() - t_start
            cpu = _cpu_s(emu.pid) - cpu0
            c.close()
        steps = R.u32_delta(first.sample_counter, inp.sample_counter)
        late = inp.late_steps - first.late_steps
        print(
            f"| realtime, plant step {step_s * 1e6:g} us, emulator process + one FC23 per ms "
            f"for {seconds:g} s | keeps up, counts late steps | {k / wall:.0f} FC23/s; plant "
            f"time advanced {R.u32_delta(first.plant_time_us, inp.plant_time_us) / 1e6:.3f} s "
            f"in {wall:.3f} s wall; {steps} steps, {late} late (> 2 ms behind); emulator CPU "
            f"{100 * cpu / wall:.0f}% of one core; faults {inp.faults!r} |"
        )


def server_cost() -> None:
    """CPU per FC23 inside the emulator process (no sockets): framing + registers + one period."""
    from brakebench.emulator.modbus_tcp import handle_pdu
    from brakebench.emulator.server import build_rig

    rig = build_rig(mode="lockstep", script={"hand": HAND_DOC, "fidelity": "rigid"})
    (ws,) = R.DEFAULT_MAP.command_spans()
    (rs,) = R.DEFAULT_MAP.input_spans()
    pdus = []
    for k in range(3000):
        _, words = R.pack_command(R.Command(True, k + 1, (0.2, 0.2, 0.0, 0.0)))[1]
        pdus.append(
            struct.pack(
                f">BHHHHB{len(words)}H",
                23,
                rs.address,
                rs.count,
                ws.address,
                len(words),
                2 * len(words),
                *words,
            )
        )
    t0 = time.perf_counter()
    for p in pdus:
        handle_pdu(rig, 1, p, 0.0)
    per = (time.perf_counter() - t0) / len(pdus)
    plant = Plant(DESIGN, HAND, PlantConfig())
    s = plant.initial_state()
    t0 = time.perf_counter()
    for _ in range(3000):
        s = plant.step(s, PlantCommand((0.2, 0.2, 0.0, 0.0)), 1e-3)
    step = (time.perf_counter() - t0) / 3000
    print(
        f"| emulator CPU per lockstep FC23 (no socket): framing + map + 1 ms plant period | - | "
        f"{per * 1e6:.0f} us, of which the plant step {step * 1e6:.0f} us |"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--realtime-s", type=float, default=10.0)
    ap.add_argument("--only", choices=("targets", "components", "speed", "extremes"), default=None)
    args = ap.parse_args()
    import json
    import tempfile

    print(
        f"# bench_emulator ({'quick' if args.quick else 'full'}; python {sys.version.split()[0]}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "wall.json"
        script.write_text(
            json.dumps(
                {
                    "name": "sec8",
                    "design": "after",
                    "fidelity": {"level": "rigid"},
                    "walls": [
                        {"point_m": [WALL_X, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}
                    ],
                    "hand": HAND_DOC,
                }
            )
        )
        if args.only in (None, "targets"):
            print("\n### Targets\n")
            print("| target | wanted | measured |")
            print("|---|---|---|")
            target_plant_alone()
            server_cost()
            target_lockstep_modbus(script)
            target_realtime(script, args.realtime_s)
    if args.only in (None, "components"):
        components()
    if args.only in (None, "speed"):
        speed_accuracy(args.quick)
    if args.only in (None, "extremes"):
        extremes(args.quick)
    print(f"\n(load average {os.getloadavg()[0]:.2f} at the end)")


if __name__ == "__main__":
    main()
