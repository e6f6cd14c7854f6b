"""Counterfactual replay (the paper's Fig. 15): a logged run again, in lockstep, under another
design, controller or scene, with the same operator.

"The same operator" has two readings; :func:`replay_document` builds either and says which:

* ``force`` — the recorded hand force F_h applied again, open loop
  (``hand.kind = "recorded_force"``): the operator pushes exactly as before whatever the
  handle does. Faithful to the forces of the source; blind to how a person reacts.
* ``intent`` — the operator's *intent* replayed through the emulator's impedance hand, which
  reacts to the handle as a hand would. When the source was emulated from a hand script, the
  intent is that script, replayed as it was (``operator: "script"``): under the source's own
  design and controller the replay then reproduces the source bit for bit. Otherwise (a real
  rig, an open-loop source, or on request) the target is inferred from the log
  (``operator: "inferred"``, :func:`infer_target`) with the impedance of the source's hand
  (document defaults when it had none).

The replay runs through ``brakebench run``'s machinery (bench process, emulator in lockstep);
its log's ``meta.json`` and ``summary.json`` carry ``replay``: the source, the mode, the
operator and the design and controller replayed under.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from brakebench.control.experiment import HandScript, parse_experiment

MODES = ("force", "intent")
INTENT_FROM = ("auto", "script", "log")
#: document defaults of the hand's impedance (control/experiment.py), used to infer a target
#: from a log whose source had no scripted hand
DEFAULT_HAND_K_N_PER_M = 400.0
DEFAULT_HAND_B_NS_PER_M = 10.0


def infer_target(t_s: np.ndarray, x_m: np.ndarray, f_n: np.ndarray, k_n_per_m: float,
                 b_ns_per_m: float) -> np.ndarray:
    """The impedance hand's target x_t that explains the measured hand force.

    The hand is F = K (x_t − x) + B (ẋ_t − ẋ) (+ a press, which a target offset of press/K
    explains as well). With e = x_t − x this is B ė + K e = F: the hand's displacement e
    follows from F alone, with no velocity estimate (the log's velocity is filtered and lags).
    Implicit Euler per sample, e_0 = F_0 / K (the hand at rest at the start); x_t = x + e.
    Per axis; arrays of shape (n,) and (n, 2).
    """
    if not k_n_per_m > 0:
        raise ValueError("hand stiffness: must be > 0 N/m to infer a target from a force")
    f = np.asarray(f_n, dtype=float)
    e = np.empty_like(f)
    e[0] = f[0] / k_n_per_m
    dt = np.diff(np.asarray(t_s, dtype=float))
    for k in range(1, f.shape[0]):
        c = b_ns_per_m / dt[k - 1]
        e[k] = (f[k] + c * e[k - 1]) / (k_n_per_m + c)
    return np.asarray(x_m, dtype=float) + e


def _document(experiment: dict) -> dict:
    """A parsed experiment (meta.json's ``experiment``) back in document form."""
    doc = {k: v for k, v in experiment.items() if k != "fidelity_source" and v is not None}
    hand = doc.get("hand")
    if isinstance(hand, dict) and "segments" in hand:
        doc["hand"] = {**hand, "segments": [{k: v for k, v in s.items() if v is not None}
                                            for s in hand["segments"]]}
    return doc


def replay_document(meta: dict, table, mode: str, design: str | dict | None = None,
                    controller: str | None = None, walls: list | None = None,
                    intent_from: str = "auto", source_id: str | None = None
                    ) -> tuple[dict, dict]:
    """The replay's experiment document and its ``replay`` record (see the module docstring).

    ``meta`` is the source log's metadata (its ``experiment`` document); ``table`` its
    telemetry (pyarrow); ``walls`` replaces the scene's walls when given.
    """
    if mode not in MODES:
        raise ValueError(f"--mode: must be one of {list(MODES)}, got {mode!r}")
    if intent_from not in INTENT_FROM:
        raise ValueError(f"--intent-from: must be one of {list(INTENT_FROM)}, got "
                         f"{intent_from!r}")
    src = meta.get("experiment")
    if not src:
        raise ValueError("source: the log has no experiment document (meta.json) to replay")
    doc = _document(src)
    parsed = parse_experiment(doc)  # the source as it ran
    t = table.column("t_s").to_numpy()
    if t.size < 2:
        raise ValueError("source: the log has fewer than 2 samples")
    x = np.column_stack([table.column("x_m").to_numpy(), table.column("y_m").to_numpy()])
    f = np.column_stack([table.column("fhx_n").to_numpy(), table.column("fhy_n").to_numpy()])
    ok = np.isfinite(t) & np.isfinite(x).all(axis=1) & np.isfinite(f).all(axis=1)
    t, x, f = t[ok], x[ok], f[ok]
    hand = parsed.hand
    start = list(hand.start_m) if hand is not None else [float(x[0, 0]), float(x[0, 1])]
    motion = [list(m) for m in hand.motion_intervals()] if hand is not None else None
    rec: dict[str, Any] = {"of": source_id or meta.get("id") or src.get("name"), "mode": mode}
    if mode == "force":
        doc["hand"] = {"kind": "recorded_force", "start_m": start, "t_s": t.tolist(),
                       "force_n": f.tolist(), "motion_s": motion}
        rec["operator"] = "recorded"
        rec["operator_text"] = ("the recorded hand force F_h, applied open loop "
                                f"({t.size} samples)")
    else:
        scripted = isinstance(hand, HandScript) or (hand is not None and
                                                   hand.kind == "recorded_target")
        if intent_from == "script" and not scripted:
            raise ValueError("--intent-from script: the source has no hand script (a real rig "
                             "or an open-loop replay); use --intent-from log")
        if scripted and intent_from != "log":
            rec["operator"] = "script"
            rec["operator_text"] = "the source's hand script, replayed as it was"
        else:
            if getattr(hand, "stiffness_n_per_m", 0.0) > 0:  # the source's own impedance
                k, b = hand.stiffness_n_per_m, hand.damping_ns_per_m
            else:
                k, b = DEFAULT_HAND_K_N_PER_M, DEFAULT_HAND_B_NS_PER_M
            target = infer_target(t, x, f, k, b)
            doc["hand"] = {"kind": "recorded_target", "start_m": start, "t_s": t.tolist(),
                           "target_m": target.tolist(), "stiffness_n_per_m": k,
                           "damping_ns_per_m": b, "motion_s": motion}
            rec["operator"] = "inferred"
            rec["operator_text"] = (f"the hand target inferred from the log's F_h and x "
                                    f"(K = {k:g} N/m, B = {b:g} N·s/m)")
    if design is not None:
        doc["design"] = design
    if controller is not None:
        doc["controller"] = controller
    if walls is not None:
        doc["walls"] = walls
    doc["duration_s"] = parsed.duration_s
    doc["name"] = f"{parsed.name}-replay"[:200]
    if doc["hand"].get("motion_s") is None:
        doc["hand"].pop("motion_s", None)
    exp = parse_experiment(doc)  # validated with everything the replay changed
    design_name = exp.design if isinstance(exp.design, str) else exp.design.get("name", "custom")
    rec.update(design=Path(str(design_name)).stem, controller=exp.controller,
               source_design=src.get("design") if isinstance(src.get("design"), str)
               else "custom", source_controller=src.get("controller"),
               scene="replaced" if walls is not None else "the source's")
    return doc, rec


def load_walls(path: str | Path) -> list:
    """``--scene FILE``: the walls of an experiment document or of ``{"walls": [...]}``."""
    from brakebench.control.jsondoc import read_document

    d = read_document(path)
    if not isinstance(d, dict) or not isinstance(d.get("walls"), list):
        raise ValueError(f"{path}: a scene needs a \"walls\" list")
    return d["walls"]


def run_lockstep(doc: dict, data_dir: str | Path, experiment_id: str,
                 start_timeout_s: float = 60.0) -> dict:
    """Run ``doc`` in lockstep against the emulator (as ``brakebench run``); its summary."""
    from .client import BenchClient

    exp = parse_experiment(doc)
    client = BenchClient.spawn(rig="emulator", design=doc.get("design", "after"),
                               emulator_mode="lockstep", data_dir=Path(data_dir),
                               rate_hz=exp.control_rate_hz, controller=exp.controller,
                               realtime=False, scene=doc, start_timeout_s=start_timeout_s)
    try:
        return client.run_to_end(experiment_id, doc, exp.duration_s, "the replay")
    finally:
        client.close()


def annotate(log_dir: str | Path, rec: dict) -> None:
    """Write ``replay`` into the replay log's meta.json and summary.json."""
    from .logwriter import _write_json

    for name in ("meta.json", "summary.json"):
        p = Path(log_dir) / name
        if p.is_file():
            d = json.loads(p.read_text())
            d["replay"] = rec
            _write_json(p, d)


def replay_id(meta: dict, rec: dict) -> str:
    src = str(rec.get("of") or "run")[:60]
    return f"{src}-replay-{rec['mode']}-{rec['design']}-{rec['controller']}-" \
           f"{time.strftime('%Y%m%dT%H%M%S')}"


def clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [clean(x) for x in v]
    return v


def compact_document(doc: dict, rec: dict) -> dict:
    """The replay's document without its recorded samples (for lists of runs: the full
    document, samples and all, is in the replay log's ``meta.json``)."""
    hand = doc.get("hand") or {}
    if hand.get("kind") in ("recorded_force", "recorded_target"):
        t = hand.get("t_s") or []
        hand = {"kind": hand["kind"], "start_m": hand.get("start_m"), "samples": len(t),
                "t_s_range": [t[0], t[-1]] if t else None, "from": rec.get("of")}
    return {**doc, "hand": hand}
