"""``brakebench run``: an experiment, headless (``brakebench timing`` is :mod:`.cmd_timing`).

It drives the bench process through :class:`brakebench.runtime.client.BenchClient`, except
``run --transport inprocess``, which runs the loop and the lockstep emulator in this process.

* ``run EXPERIMENT.json [--design D] [--controller C] [--rig emulator|modbus://HOST:PORT]
  [--realtime] [--summary-json] [--data-dir DIR] [--accuracy default|reference]
  [--plant-step-s S] [--integrator implicit|karnopp] [--fidelity kinematic|rigid]
  [--control-rate-hz HZ] [--velocity-filter KIND[:PARAM]] [--start-timeout-s S]
  [--transport modbus|inprocess] [--plant-engine auto|python|compiled]
  [--cycle-engine auto|python|compiled]
  [--smooth-hysteresis-deg DEG] [--smooth-fade-ms MS] [--pathfollow-deadband-deg DEG]
  [--pathfollow-converge-mm MM]`` — against the emulator in lockstep by default
  (``--realtime`` for wall-clock time; ``--transport inprocess``: loop and plant in this
  process, :mod:`brakebench.runtime.inprocess`); writes the log under ``DIR/logs/<id>/`` and
  prints the summary (``--summary-json``: one JSON object).
  Exit 0 when the experiment completed, 1 when it faulted or was stopped.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

from brakebench.control.controller_settings import SETTINGS, edge_value_to_doc
from brakebench.control.experiment import parse_experiment
from brakebench.control.model.enums import (
    CONTROLLERS,
    ENGINES,
    FIDELITY_LEVELS,
    INTEGRATORS,
    LOCKSTEP_ENGINES,
    TRANSPORTS,
)
from brakebench.control.model.limits import default_plant_step_s
from brakebench.control.model.presets import ACCURACY_PRESETS

SUMMARY_KEYS = ("status", "reason", "duration_s", "max_gamma_deg", "stuck_s", "jammed_s",
                "stop_hits", "max_penetration_m", "distance_along_wall_m", "achieved_rate_hz",
                "overruns", "log_path")


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _load_doc(path: str) -> dict:
    from brakebench.control.jsondoc import read_document

    doc = read_document(path)  # a duplicate key or a deep nesting: one line (control/jsondoc.py)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: an experiment must be a JSON object")
    return doc


def _log_id(name: str, *parts: str) -> str:
    """The log's id from the experiment's name (any printable text, control.experiment's
    check_name, as over the API) and ``parts``: letters, digits, ``_ . -`` only, at most 100
    characters, starting with a letter or digit (the bench's rule for a log directory)."""
    def safe(s: str) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)

    tail = "-" + "-".join(safe(p) for p in parts)
    head = safe(name).lstrip("_.-")[:max(1, 100 - len(tail))].rstrip("_.-") or "experiment"
    return (head + tail)[:100]


def _bench_errors_as_one_line(fn, args: argparse.Namespace) -> int:
    """Run a subcommand; a BenchError becomes one line on stderr and exit code 1."""
    from brakebench.runtime.client import BenchError

    try:
        return fn(args)
    except BenchError as exc:
        print(f"brakebench: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1


def cmd_run(args: argparse.Namespace) -> int:
    return _bench_errors_as_one_line(_run, args)


def _run(args: argparse.Namespace) -> int:
    from brakebench.runtime.client import BenchClient

    doc = _load_doc(args.experiment)
    if args.design:
        doc["design"] = args.design
    if args.controller:
        doc["controller"] = args.controller
    # every knob the command line sets goes into the document, so that it is validated with
    # the rest, reaches the bench process and is recorded in the run's metadata
    cli: set[str] = set()  # ... and its numerics name the command line as their source
    for flag, key in (("control_rate_hz", "control_rate_hz"), ("plant_step_s", "plant_step_s"),
                      ("integrator", "integrator"), ("velocity_filter", "velocity_filter"),
                      ("accuracy", "accuracy")):
        if getattr(args, flag, None) is not None:
            doc[key] = getattr(args, flag)
            cli.add(key)
    for s in SETTINGS:  # degrees, ms, mm on the command line; the document's SI value
        v = getattr(args, s.flag[2:].replace("-", "_"), None)
        if v is not None:
            doc[s.key] = edge_value_to_doc(s, v)
    if args.fidelity is not None:
        fid = doc.get("fidelity")
        doc["fidelity"] = ({**fid, "level": args.fidelity} if isinstance(fid, dict)
                           else args.fidelity)
        cli.add("fidelity")
    knob_sources = dict.fromkeys(sorted(cli), "command line")
    exp = parse_experiment(doc)  # one-line error naming the field, before any process starts
    if args.rig == "emulator" and exp.hand is not None:  # a start the plant cannot step from
        from brakebench.emulator.plant import check_start

        check_start(doc.get("design", "after"), exp.hand.start_m)
    if exp.accuracy is not None:
        # the plant step the emulator takes when neither the preset nor an option sets one
        mode = "realtime" if args.realtime else "lockstep"
        step = (f"{exp.plant_step_s:g} s" if exp.plant_step_s is not None else
                f"{default_plant_step_s(mode):g} s (the emulator's {mode} default)")
        print(f"brakebench: accuracy {exp.accuracy}: plant step {step}, integrator "
              f"{exp.integrator or 'implicit'}, velocity filter "
              f"{exp.velocity_filter or 'lowpass:150'} (explicit options win over the preset)",
              file=sys.stderr)
    design = doc.get("design", "after")
    data_dir = Path(args.data_dir) if args.data_dir else Path("data")
    design_name = design if isinstance(design, str) else design.get("name", "custom")
    exp_id = _log_id(exp.name, Path(str(design_name)).stem, exp.controller,
                     time.strftime('%Y%m%dT%H%M%S'))
    transport = getattr(args, "transport", "modbus")
    plant_engine = getattr(args, "plant_engine", None)
    engine = {"plant_engine": plant_engine} if plant_engine else None
    cycle_engine = getattr(args, "cycle_engine", None) or "auto"
    lockstep_engine = getattr(args, "lockstep_engine", None) or "loop"
    if lockstep_engine == "fused":
        if args.rig != "emulator" or args.realtime:
            raise ValueError("--lockstep-engine: fused runs the emulator in lockstep in this "
                             "process; it needs --rig emulator and no --realtime")
        transport = "inprocess"  # the fused engine runs in this process
    if transport == "inprocess":
        if args.rig != "emulator" or args.realtime:
            raise ValueError("--transport: inprocess runs the emulator in lockstep in this "
                             "process; it needs --rig emulator and no --realtime")
        from brakebench.device.profile import load_profile

        if args.profile and load_profile(args.profile).layout() is not None:
            raise ValueError("--transport: inprocess serves the native register map only; a "
                             "profile with devices runs over Modbus (--transport modbus)")
        from brakebench.runtime.inprocess import run_experiment

        summary = run_experiment(doc, data_dir=data_dir, experiment_id=exp_id,
                                 profile=args.profile, emulator_options=engine,
                                 cycle_engine=cycle_engine,
                                 knob_sources=knob_sources,
                                 lockstep_engine=lockstep_engine).summary
        from brakebench.runtime.fused import fallback_note

        note = fallback_note(summary)
        if note:
            print(f"brakebench: {note}", file=sys.stderr)
        return _print_summary(summary, args)
    mode = "realtime" if args.realtime else "lockstep"
    client = BenchClient.spawn(rig=args.rig, design=design, profile=args.profile,
                               emulator_mode=mode, data_dir=data_dir,
                               rate_hz=exp.control_rate_hz, controller=exp.controller,
                               realtime=args.realtime,
                               # as `serve` and `timing`: a realtime emulator at SCHED_FIFO
                               # within its CPU budget (brakebench/realtime/scheduling.py)
                               emulator_priority="fifo" if args.realtime else "normal",
                               emulator_options=engine if args.rig == "emulator" else None,
                               scene=doc if args.rig == "emulator" else None,
                               start_timeout_s=args.start_timeout_s,
                               cycle_engine=cycle_engine, knob_sources=knob_sources)
    try:
        summary = client.run_to_end(exp_id, doc, exp.duration_s)
    finally:
        client.close()
    return _print_summary(summary, args)


def write_csv_if_asked(summary: dict, args: argparse.Namespace) -> bool:
    """``--csv``: telemetry.csv beside the run's telemetry.parquet (the log is written as
    Parquet only); False (and one line on stderr) when it cannot be written."""
    log_path = summary.get("log_path")
    if not getattr(args, "csv", False) or not log_path or not Path(log_path).is_dir():
        return True
    from brakebench.runtime.logwriter import write_csv

    try:
        write_csv(log_path)
    except OSError as exc:
        print(f"brakebench: --csv: cannot write {Path(log_path) / 'telemetry.csv'} "
              f"({type(exc).__name__}: {exc})", file=sys.stderr)
        return False
    return True


def _print_summary(summary: dict, args: argparse.Namespace) -> int:
    wrote = write_csv_if_asked(summary, args)
    summary = _clean(summary)
    if args.summary_json:
        print(json.dumps(summary))
    else:
        for k in SUMMARY_KEYS:
            v = summary.get(k)
            print(f"{k:>24}: {round(v, 6) if isinstance(v, float) else v}")
        for k, v in (summary.get("numerics") or {}).items():
            print(f"{k:>24}: {v}")
    return 0 if summary.get("status") == "completed" and wrote else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run an experiment headless (emulator in lockstep by default)")
    p.add_argument("experiment", help="experiment JSON (see control/experiment.py)")
    p.add_argument("--design", help="built-in design (before, after) or design JSON file")
    p.add_argument("--controller", choices=CONTROLLERS)
    p.add_argument("--rig", default="emulator",
                   help="emulator (default), modbus://HOST:PORT, or profile (the devices of "
                        "--profile, at their own addresses)")
    p.add_argument("--profile", help="device profile JSON (device/profile.py)")
    p.add_argument("--realtime", action="store_true",
                   help="emulator in realtime mode, SCHED_FIFO if permitted (default: lockstep)")
    p.add_argument("--data-dir", help="where logs go (default ./data)")
    p.add_argument("--summary-json", action="store_true", help="print the summary as one JSON")
    p.add_argument("--csv", action="store_true",
                   help="also write telemetry.csv beside the log's telemetry.parquet")
    p.add_argument("--accuracy", choices=tuple(ACCURACY_PRESETS),
                   help="preset for plant step, integrator and velocity filter (explicit "
                        "options win); says what it picked on stderr")
    p.add_argument("--plant-step-s", type=float, default=None,
                   help="emulator's internal plant step [s] (default: lockstep min(period, "
                        "1 ms), realtime 0.25 ms)")
    p.add_argument("--integrator", choices=INTEGRATORS, default=None,
                   help="emulator's dry-friction integrator (default implicit)")
    p.add_argument("--fidelity", choices=FIDELITY_LEVELS, default=None,
                   help="plant fidelity (default: the experiment's, else rigid with walls and "
                        "kinematic without; kinematic with walls is refused)")
    p.add_argument("--control-rate-hz", type=float, default=None,
                   help="control loop rate (default: the experiment's, else 1000)")
    p.add_argument("--velocity-filter", default=None, metavar="KIND[:PARAM]",
                   help="velocity estimator: diff, window:N or lowpass:HZ (default lowpass:150)")
    for s in SETTINGS:
        p.add_argument(s.flag, type=float, default=None, metavar=s.edge_unit.upper(),
                       help=f"{s.help} [{s.edge_unit}] (default: the experiment's "
                            f"{s.key}, else {s.default * s.edge_per_si:.4g})")
    p.add_argument("--transport", choices=TRANSPORTS, default="modbus",
                   help="between the loop and the emulator: modbus (default: the bench process "
                        "and an emulator process over Modbus TCP, as a real rig) or inprocess "
                        "(lockstep only: the same loop and plant in this process, no socket; "
                        "the same log bit for bit, faster)")
    p.add_argument("--plant-engine", choices=ENGINES, default=None,
                   help="the emulator's rigid plant step (default auto: python in lockstep, "
                        "bit-identical on every machine; compiled: numba, agrees with python "
                        "to rounding, faster)")
    p.add_argument("--cycle-engine", choices=ENGINES, default=None,
                   help="the loop's control cycle (both transports): auto (default: python in "
                        "lockstep, bit-identical on every machine; compiled in realtime), "
                        "python, or compiled (numba, agrees with python to ~1e-9 relative)")
    p.add_argument("--lockstep-engine", choices=LOCKSTEP_ENGINES, default="loop",
                   help="lockstep: loop (default: the control loop's thread, over --transport) "
                        "or fused (the whole cycle compiled, one call per block of cycles, in "
                        "this process: the log of --plant-engine compiled --cycle-engine "
                        "compiled; a scene it cannot run goes to the loop, said on stderr)")
    p.add_argument("--start-timeout-s", type=float, default=60.0,
                   help="how long to wait for the bench process to start, and for its first "
                        "link and fresh samples (default 60 each; a numba compile on a cold "
                        "cache does not count)")
    p.set_defaults(func=cmd_run)

