"""The numerics of a run: what the emulator's plant resolves to for a scene, and what a run
records of it (shared by the bench process and the in-process runner,
:mod:`brakebench.runtime.inprocess`, so both build the same plant and record the same
numerics)."""

from __future__ import annotations

import math
from dataclasses import asdict

from brakebench.control.experiment import Fidelity, parse_experiment
from brakebench.control.model.enums import ENGINES
from brakebench.control.model.limits import plant_step_s

from brakebench import jit


def _knob_source(doc: dict, exp, key: str) -> str:
    """Where an experiment's knob came from: the document itself or its accuracy preset."""
    if exp.accuracy is not None and doc.get(key) is None:
        return f"preset {exp.accuracy}"
    return "experiment"


def plant_numerics(emulator_options: dict | None, scene_doc: dict | None, mode: str,
                   rate_hz: float) -> tuple[dict, dict]:
    """The emulator's options for a scene and what they resolve to, with their sources.

    An experiment's ``plant_step_s`` / ``integrator`` take precedence over the bench's
    ``emulator_options``; the fidelity is the scene's (chosen from its walls when the
    document gives none), or the emulator's default ``rigid`` without a scene. Shared by the
    bench process and the in-process runner (:mod:`brakebench.runtime.inprocess`), so both
    build the same plant and record the same numerics.
    """
    options = dict(emulator_options or {})
    exp = parse_experiment(scene_doc) if scene_doc is not None else None
    sources = {}
    for key in ("plant_step_s", "integrator"):
        val = getattr(exp, key) if exp is not None else None
        if val is not None:
            options[key], sources[key] = val, _knob_source(scene_doc, exp, key)
        else:
            sources[key] = "bench" if options.get(key) is not None else "default"
    step = plant_step_s(options.get("plant_step_s"), mode)  # checked, or the mode's default
    info = {"plant_step_s": step, "plant_step_source": sources["plant_step_s"],
            "integrator": options.get("integrator") or "implicit",
            "integrator_source": sources["integrator"],
            "plant_engine": lockstep_engine(options.get("plant_engine"))
            if mode == "lockstep" else options.get("plant_engine") or "auto",
            # what was asked; plant_engine is what runs (the emulator resolves ``auto``)
            "plant_engine_requested": options.get("plant_engine") or "auto"}
    if mode == "lockstep":  # the emulator splits each period into equal steps <= step
        period = lockstep_period_us(rate_hz) * 1e-6
        info["plant_step_effective_s"] = period / max(1, math.ceil(period / step - 1e-9))
    if exp is not None:
        info["fidelity"] = asdict(exp.fidelity)
        info["fidelity_source"] = exp.fidelity_source
    else:
        info["fidelity"] = asdict(Fidelity())
        info["fidelity_source"] = "emulator default (no scene)"
    return options, info


def lockstep_engine(plant_engine: str | None) -> str:
    """The plant engine a lockstep emulator runs for ``--plant-engine`` (``auto`` keeps the
    Python step in lockstep: :func:`brakebench.emulator.server.resolve_engine`)."""
    if plant_engine is not None and plant_engine not in ENGINES:
        raise ValueError(f"plant_engine: must be auto, python or compiled, got {plant_engine!r}")
    return "compiled" if plant_engine == "compiled" else "python"


#: the numerics key that records where each document knob came from
KNOB_SOURCE_KEYS = {"plant_step_s": "plant_step_source", "integrator": "integrator_source",
                    "velocity_filter": "velocity_filter_source",
                    "control_rate_hz": "control_rate_hz_source", "fidelity": "fidelity_source",
                    "accuracy": "accuracy_source"}
#: the source of a knob given on the command line (``brakebench run --plant-step-s …``)
COMMAND_LINE = "command line"


def run_numerics(plant_info: dict, rig: str, doc: dict, exp, transport: str = "modbus",
                 sources: dict | None = None) -> dict:
    """What a run records of its numerics (metadata and summary): the plant's resolved knobs,
    the rig, the transport between loop and rig (``modbus`` or ``inprocess``), the accuracy
    preset and where the velocity filter and the control rate came from. ``sources`` names
    the document keys another layer set (``{"plant_step_s": "command line"}`` for
    ``brakebench run``): where such a knob would read ``experiment``, it reads that instead."""
    numerics = dict(plant_info)
    numerics["numerics_version"] = jit.NUMERICS_VERSION
    numerics["rig"] = rig
    numerics["transport"] = transport
    # the control loop's thread ran the cycles (runtime/fused.py records "fused" instead)
    numerics["lockstep_engine"] = "loop"
    numerics["accuracy"] = exp.accuracy
    if exp.accuracy is not None:
        numerics["accuracy_source"] = "experiment"
    numerics["velocity_filter_source"] = (_knob_source(doc, exp, "velocity_filter")
                                          if exp.velocity_filter is not None else "bench")
    # the loop runs at the bench's rate; a document that names it must agree (checked at start)
    numerics["control_rate_hz_source"] = ("experiment" if doc.get("control_rate_hz") is not None
                                          else "bench")
    for key, src in (sources or {}).items():
        name = KNOB_SOURCE_KEYS.get(key)
        if name is not None and numerics.get(name) == "experiment":
            numerics[name] = src
    return numerics


def lockstep_period_us(rate_hz: float) -> int:
    """The lockstep emulator's period for a loop rate (what the bench starts it with)."""
    return max(10, round(1e6 / rate_hz))

