"""``brakebench replay`` — a logged run again under another design, controller or scene.

* ``replay ID|LOG --mode force|intent [--design D] [--controller C] [--scene FILE]
  [--intent-from auto|script|log] --out DIR [--data-dir DIR] [--summary-json]`` — runs the
  replay in lockstep against the emulator (:mod:`brakebench.runtime.replay` says what the two
  modes mean) and writes its log to ``DIR/logs/<id>/`` (``meta.json`` and ``summary.json``
  carry ``replay``: the source, mode and operator) and the source and the replay side by side
  to ``DIR/logs/<id>/compare/compare-*.png``. Exit 0 when the replay completed, 1 when not.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from brakebench.control.model.enums import CONTROLLERS, LOCKSTEP_ENGINES

from .cmd_report import data_dir, resolve_source
from .cmd_run import write_csv_if_asked


def cmd_replay(args: argparse.Namespace) -> int:
    from brakebench.report.cache import side_by_side
    from brakebench.report.source import read_meta, read_table
    from brakebench.runtime import replay as rp
    from brakebench.runtime.client import BenchError

    log = resolve_source(args.source, data_dir(args.data_dir))
    meta = read_meta(log)
    table = read_table(log)
    walls = rp.load_walls(args.scene) if args.scene else None
    source_id = meta.get("id") or (meta.get("summary") or {}).get("id") or (
        log.name if log.is_dir() else log.parent.name)
    doc, rec = rp.replay_document(meta, table, args.mode, args.design, args.controller, walls,
                                  args.intent_from, source_id=source_id)
    rec["source_log"] = str(log.resolve())
    out = Path(args.out)
    eid = rp.replay_id(meta, rec)
    print(f"brakebench: replay of {rec['of']} ({args.mode}: {rec['operator_text']}) under "
          f"{rec['design']} / {rec['controller']}", file=sys.stderr)
    try:
        if args.lockstep_engine == "fused":  # in this process; a recorded hand: the loop
            from brakebench.runtime.fused import fallback_note
            from brakebench.runtime.inprocess import run_experiment

            summary = run_experiment(doc, data_dir=out, experiment_id=eid,
                                     lockstep_engine="fused").summary
            if fallback_note(summary):
                print(f"brakebench: {fallback_note(summary)}", file=sys.stderr)
        else:
            summary = rp.run_lockstep(doc, out, eid, args.start_timeout_s)
    except BenchError as exc:
        print(f"brakebench: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    summary = rp.clean({**summary, "replay": rec})
    log_path = summary.get("log_path")
    wrote = write_csv_if_asked(summary, args)
    if log_path:
        rp.annotate(log_path, rec)
        if summary.get("status") == "completed":
            summary["compare"] = [str(p) for p in side_by_side(
                [log, Path(log_path)], Path(log_path) / "compare")]
    if args.summary_json:
        print(json.dumps(summary))
    else:
        for k in ("status", "reason", "duration_s", "max_gamma_deg", "stuck_s",
                  "stuck_moving_s", "max_penetration_m", "distance_along_wall_m", "log_path"):
            v = summary.get(k)
            print(f"{k:>24}: {round(v, 6) if isinstance(v, float) else v}")
        for k in ("of", "mode", "operator", "design", "controller", "scene"):
            print(f"{'replay.' + k:>24}: {rec[k]}")
        for p in summary.get("compare", []):
            print(f"{'compare':>24}: {p}")
    return 0 if summary.get("status") == "completed" and wrote else 1


def register(sub: argparse._SubParsersAction) -> None:
    from brakebench.runtime.replay import INTENT_FROM, MODES

    p = sub.add_parser("replay", help="a logged run again in lockstep under another design, "
                                      "controller or scene (paper Fig. 15)")
    p.add_argument("source", metavar="ID|LOG", help="experiment id, log directory or log file")
    p.add_argument("--mode", choices=MODES, required=True,
                   help="force: the recorded hand force, open loop; intent: the operator's "
                        "target through the impedance hand (the script, or inferred)")
    p.add_argument("--design", help="built-in design (before, after) or design JSON file "
                                    "(default: the source's)")
    p.add_argument("--controller", choices=CONTROLLERS, help="default: the source's")
    p.add_argument("--scene", help="JSON with the walls to use instead (an experiment or "
                                   "{\"walls\": [...]})")
    p.add_argument("--intent-from", choices=INTENT_FROM, default="auto",
                   help="intent: the source's hand script (script), inferred from the log "
                        "(log), or the script when there is one (auto, default)")
    p.add_argument("--out", required=True, help="data directory for the replay's log")
    p.add_argument("--data-dir", help="the service's data directory for ids")
    p.add_argument("--summary-json", action="store_true", help="print the summary as one JSON")
    p.add_argument("--csv", action="store_true",
                   help="also write telemetry.csv beside the replay log's telemetry.parquet")
    p.add_argument("--start-timeout-s", type=float, default=60.0)
    p.add_argument("--lockstep-engine", choices=LOCKSTEP_ENGINES, default="loop",
                   help="loop (default: the bench process over Modbus) or fused (the whole "
                        "cycle compiled, in this process; see brakebench run)")
    p.set_defaults(func=cmd_replay)
