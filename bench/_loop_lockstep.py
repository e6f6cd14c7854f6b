"""bench_loop's §8 sections, run in lockstep: the wall (``--only wall``), the plant-step and
integrator convergence (``--only convergence``), the control rate (``--only rates``), and the
run they share (:func:`run_lockstep`: §8 against the in-thread emulator over TCP, the log kept
in memory). ``bench/bench_loop.py`` is the command line; ``bench_convergence.py`` runs the same
:func:`run_lockstep`.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from brakebench.control.cycle import CycleConfig
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.fme import LABELS
from brakebench.control.passive import ControlParams

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "wall_following.json"
PAPER_GAMMA_MAX_DEG = 65.8


# ------------------------------------------------------------------------------ lockstep runs
class MemorySink:
    def __init__(self):
        self.rows = []
        self.columns = None

    def begin(self, experiment_id, meta):
        self.columns = meta["columns"]
        return "memory"

    def row(self, values):
        self.rows.append(values)

    def end(self, summary):
        pass

    def table(self):
        a = np.array(self.rows, dtype=float)
        return {c: a[:, j] for j, c in enumerate(self.columns)}


def run_lockstep(doc: dict, design: str, controller: str, rate_hz: float = 1000.0,
                 plant_step_s: float | None = None, integrator: str = "implicit"):
    """§8 in lockstep against the in-thread emulator; returns (summary, columns).

    ``plant_step_s`` None is the emulator's lockstep default: min(period, 1 ms)."""
    from brakebench.control.loop import ControlLoop, LoopConfig
    from brakebench.device.modbus import ModbusDevice
    from brakebench.device.profile import load_profile
    from brakebench.emulator.server import run_emulator_in_thread

    doc = {**doc, "design": design, "controller": controller, "control_rate_hz": rate_hz}
    exp = parse_experiment(doc)
    d = load_design(design)
    prof = load_profile(None, d.limits)
    sink = MemorySink()
    with run_emulator_in_thread(design=design, mode="lockstep", script=doc,
                                lockstep_period_us=round(1e6 / rate_hz),
                                plant_step_s=plant_step_s, integrator=integrator) as emu:
        dev = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=5.0)
        cyc = CycleConfig(d, controller, ControlParams(tau_max_nm=prof.effective_torque_max_nm),
                          prof.torque_constant_nm_per_a, prof.current_max_a)
        loop = ControlLoop(dev, cyc, LoopConfig(rate_hz=rate_hz, mode="lockstep", realtime=False),
                           sink=sink)
        loop.start()
        try:
            t_end = time.monotonic() + 30
            while loop._fresh_cycles < 3 and time.monotonic() < t_end:  # noqa: SLF001
                time.sleep(0.01)
            loop.request("start", "bench", exp)
            while loop.last_summary is None:
                time.sleep(0.05)
        finally:
            loop.stop()
    return loop.last_summary, sink.table()


def normal_force_error(cols, normal=(-1.0, 0.0)) -> float:
    """RMS over in-contact cycles of (hand push into the wall − brakes' push out of it) [N]."""
    nx, ny = normal
    inside = cols["penetration_m"] > 0
    if not inside.any():
        return float("nan")
    push_in = -(cols["fhx_n"] * nx + cols["fhy_n"] * ny)
    push_out = cols["fdispx_n"] * nx + cols["fdispy_n"] * ny
    return float(np.sqrt(np.mean((push_in[inside] - push_out[inside]) ** 2)))


#: the §8 figures: summary key (or derived), column title, decimals, what counts as converged
FIGURES = (
    ("max_gamma_deg", "max γ [°]", 1, 0.5),
    ("stuck_s", "stuck in PFC [s]", 3, 0.01),
    ("stuck_moving_s", "stuck while moving [s]", 3, 0.01),
    ("max_penetration_mm", "max penetration [mm]", 3, 0.05),
    ("distance_along_wall_m", "along wall [m]", 3, 0.002),
    ("normal_force_error_n", "normal-force error RMS [N]", 2, 0.5),
)
#: plant steps of the convergence study, coarse to fine; None = the lockstep default (1 ms)
CONVERGENCE_STEPS = (None, 1e-4, 5e-5, 2.5e-5)


def figures(s: dict, cols) -> dict:
    """The §8 figures of one run (the summary's, the penetration in mm, the force error)."""
    return {**s, "max_penetration_mm": s["max_penetration_m"] * 1e3,
            "normal_force_error_n": normal_force_error(cols)}


def timed_run(doc, design, controller, rate_hz=1000.0, plant_step_s=None,
              integrator="implicit") -> tuple[dict, float]:
    t = time.perf_counter()
    s, cols = run_lockstep(doc, design, controller, rate_hz, plant_step_s, integrator)
    return figures(s, cols), time.perf_counter() - t


def _step_label(h) -> str:
    return "1 ms (default)" if h is None else f"{h:g} s"


def bench_convergence(cases=(("after", "coercive"),), steps=CONVERGENCE_STEPS) -> None:
    """Each §8 figure against the plant step (implicit), with the change between the two finest
    steps (the reference's own convergence), and against the integrator (Karnopp at the
    coarsest and the finest step)."""
    doc = json.loads(EXAMPLE.read_text())
    print("\n## §8 figures against the plant step and the integrator (1 kHz, lockstep)\n")
    head = " | ".join(f"implicit {_step_label(h)}" for h in steps)
    print(f"| design | controller | figure | {head} | change between the two finest | "
          f"karnopp {_step_label(steps[0])} | karnopp {_step_label(steps[-1])} | verdict |")
    print("|---|---|---|" + "---:|" * (len(steps) + 3) + "---|")
    for design, ctrl in cases:
        imp, wall = [], []
        for h in steps:
            f, w = timed_run(doc, design, ctrl, 1000.0, h, "implicit")
            imp.append(f)
            wall.append(w)
        kar = [timed_run(doc, design, ctrl, 1000.0, h, "karnopp")[0] for h in (steps[0],
                                                                            steps[-1])]
        for key, title, nd, tol in FIGURES:
            vals = [f[key] for f in imp]
            change = vals[-1] - vals[-2]
            spread = max(vals[1:]) - min(vals[1:])
            if abs(change) <= tol and spread <= 2 * tol:
                verdict = f"converged (±{tol:g}) from {_step_label(steps[1])}"
            elif abs(change) <= tol:
                verdict = f"last step within ±{tol:g}; spread {spread:.{nd}f} below 1 ms"
            else:
                verdict = f"NOT converged (spread {spread:.{nd}f} below 1 ms)"
            print(f"| {design} | {ctrl} | {title} | "
                  + " | ".join(f"{v:.{nd}f}" for v in vals)
                  + f" | {change:+.{nd}f} | {kar[0][key]:.{nd}f} | {kar[1][key]:.{nd}f}"
                  f" | {verdict} |")
        print(f"| {design} | {ctrl} | wall time per run [s] | "
              + " | ".join(f"{w:.1f}" for w in wall) + " | | | | |")
        sys.stdout.flush()


def bench_rates(plant_step_s: float = 2.5e-5) -> None:
    """The control rate alone, at one fixed fine plant step (the plant step alone is
    :func:`bench_convergence`); the error column is against the 1 kHz run at the same step."""
    doc = json.loads(EXAMPLE.read_text())
    print(f"\n## Control rate alone (§8 script, after, coercive, lockstep, plant step "
          f"{plant_step_s:g} s at every rate)\n")
    print("| rate [Hz] | max penetration [mm] | RMS penetration in contact [mm] "
          "| normal-force error RMS [N] | max γ [°] | stuck [s] | stuck while moving [s] "
          "| wall time [s] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for rate in (250.0, 500.0, 1000.0, 2000.0):
        t = time.perf_counter()
        s, cols = run_lockstep(doc, "after", "coercive", rate, plant_step_s)
        w = time.perf_counter() - t
        pen = cols["penetration_m"]
        inside = pen > 0
        rms_pen = float(np.sqrt(np.mean(pen[inside] ** 2))) if inside.any() else 0.0
        print(f"| {rate:.0f} | {s['max_penetration_m'] * 1e3:.3f} | {rms_pen * 1e3:.3f} "
              f"| {normal_force_error(cols):.2f} | {s['max_gamma_deg']:.1f} | {s['stuck_s']:.3f} "
              f"| {s['stuck_moving_s']:.3f} | {w:.1f} |")
        sys.stdout.flush()


# ------------------------------------------------------------------------------ §8
def bench_wall(fig_dir: Path | None) -> None:
    doc = json.loads(EXAMPLE.read_text())
    print("\n## §8 wall following (examples/wall_following.json, lockstep emulator over TCP)\n")
    print("| design | controller | max γ [°] (paper 65.8) | stuck in PFC [s] | stuck while "
          "moving [s] | max penetration [mm] | along wall [m] | normal-force error RMS [N] "
          "| reference forces used |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---|")
    runs = {}
    for design in ("after", "before"):
        for ctrl in ("passive", "approximation", "coercive"):
            s, cols = run_lockstep(doc, design, ctrl)
            runs[(design, ctrl)] = (s, cols)
            print(f"| {design} | {ctrl} | {s['max_gamma_deg']:.1f} | {s['stuck_s']:.3f} | "
                  f"{s['stuck_moving_s']:.3f} | "
                  f"{s['max_penetration_m'] * 1e3:.3f} | {s['distance_along_wall_m']:.3f} | "
                  f"{normal_force_error(cols):.2f} | {' '.join(s['reference_forces_used'])} |")
            sys.stdout.flush()
    if fig_dir is not None:
        plot_wall(runs, fig_dir)


def plot_wall(runs, fig_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    ctrls = ("passive", "approximation", "coercive")
    # 1. path
    fig, axes = plt.subplots(1, 2, figsize=(9, 5), sharey=True)
    for ax, design in zip(axes, ("after", "before"), strict=True):
        for ctrl in ctrls:
            c = runs[(design, ctrl)][1]
            ax.plot(c["x_m"] * 1e3, c["y_m"] * 1e3, label=ctrl, lw=1)
        ax.axvline(300, color="0.5", lw=1, zorder=0, label="wall x = 0.3 m")
        ax.set_title(f"design {design}")
        ax.set_xlabel("x [mm]")
        ax.set_xlim(270, 315)
    axes[0].set_ylabel("y [mm]")
    axes[0].legend(fontsize=8)
    fig.suptitle("§8 handle path (hand presses +x, moves −y)")
    fig.tight_layout()
    fig.savefig(fig_dir / "wall_path.png", dpi=110)
    plt.close(fig)
    # 2. hand force along the wall, γ, reference force in use, PFC
    for design in ("after", "before"):
        fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
        for ctrl in ctrls:
            c = runs[(design, ctrl)][1]
            t = c["t_s"] - c["t_s"][0]
            axes[0].plot(t, c["fhy_n"], lw=0.8, label=ctrl)
            g = np.degrees(c["gamma_rad"])
            g[c["penetration_m"] <= 0] = np.nan
            axes[1].plot(t, g, lw=0.8, label=ctrl)
            axes[3].plot(t, c["pfc"] * (1 + 0.1 * ctrls.index(ctrl)), lw=0.8, label=ctrl)
        axes[1].axhline(PAPER_GAMMA_MAX_DEG, color="k", ls="--", lw=0.8, label="paper max 65.8°")
        c = runs[(design, "coercive")][1]
        t = c["t_s"] - c["t_s"][0]
        act = c["active"].astype(int)
        for j in range(len(LABELS)):
            on = (act >> j & 1).astype(bool) & (c["penetration_m"] > 0)
            axes[2].plot(t[on], np.full(on.sum(), j), "|", ms=6)
        axes[2].set_yticks(range(8), LABELS)
        axes[0].set_ylabel("F_hy [N]")
        axes[1].set_ylabel("γ [°] (in contact)")
        axes[2].set_ylabel("displaying\n(coercive)")
        axes[3].set_ylabel("F_h in PFC")
        axes[3].set_xlabel("t [s]")
        axes[0].legend(fontsize=8)
        axes[1].legend(fontsize=8)
        fig.suptitle(f"§8 wall following, design {design}")
        fig.tight_layout()
        fig.savefig(fig_dir / f"wall_{design}.png", dpi=110)
        plt.close(fig)
